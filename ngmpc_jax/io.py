"""Atomic output: a command's files appear all at once or not at all.

An output folder (``--out DIR``) is checked and its temporary sibling
``.DIR.tmp-XXXXXXXX`` is created *before* the work starts (:func:`reserve`), so an
unwritable or invalid ``DIR`` costs one line and no computation. At the end the
temporary folder replaces ``DIR`` by a rename. The rules:

* ``DIR`` must not exist, be empty, or hold an earlier output of the same command
  (every output folder gets a marker file :data:`MARKER`); anything else is refused
  unless ``overwrite`` is given. A regular file or a symbolic link is never replaced.
* ``DIR`` is normalised lexically (``a/../b`` is ``b``; ``a`` is not created). Missing
  parent folders are created, and removed again if the command fails.
* Folders and files follow the umask (``os.mkdir(path, 0o777)`` and ``open(..., 0o666)``,
  not the 0700 / 0600 of :mod:`tempfile`).
* Every temporary folder, and an old output being deleted, is registered so that
  :func:`cleanup_all` (the CLI's SIGINT / SIGTERM handler) leaves nothing behind.

Every problem with the path raises :class:`OutputError`, one line naming it.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import json
import os
import secrets
import shutil
import stat
import threading
import time
from pathlib import Path

__all__ = ["atomic_dir", "reserve", "OutputDir", "OutputError", "MARKER", "cleanup_all", "show_path",
           "write_json", "atomic_write_text", "write_comparison"]

MARKER = ".ngmpc-output.json"
NAME_MAX = 255    # bytes per path component on Linux, macOS and Windows file systems
PATH_MAX = 4095   # bytes in a whole path (Linux PATH_MAX less the terminating NUL)
_TMP_STEM = 64    # bytes of DIR's name kept in the temporary names, so that they fit NAME_MAX too


class OutputError(ValueError):
    """An output path cannot be used; the message is one line that names it."""


def show_path(p) -> str:
    """``p`` for a one-line message: as given, or escaped if it holds a control character."""
    s = os.fspath(p)
    return s if s.isprintable() else repr(s)[1:-1]


_lock = threading.RLock()          # held while an output is renamed into place and by cleanup_all
_active: dict[Path, "OutputDir"] = {}


def _mkdir_unique(parent: Path, stem: str, kind: str) -> Path:
    for _ in range(100):
        p = parent / f".{stem}.{kind}-{secrets.token_hex(4)}"
        try:
            os.mkdir(p, 0o777)
            return p
        except FileExistsError:
            continue
    raise FileExistsError(errno.EEXIST, "no free temporary name", str(parent))


def _rmtree(p: Path) -> None:
    """Remove ``p``; a few tries, since a worker thread may still be writing into it."""
    for _ in range(5):
        shutil.rmtree(p, ignore_errors=True)
        if not os.path.lexists(p):
            return
        time.sleep(0.02)


_libc = None


def _exchange(a: Path, b: Path) -> bool:
    """Swap ``a`` and ``b`` atomically (Linux renameat2 RENAME_EXCHANGE); False where unsupported."""
    global _libc
    try:
        if _libc is None:
            _libc = ctypes.CDLL(None, use_errno=True)
        fn = _libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    rc = fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange)
    if rc == 0:
        return True
    e = ctypes.get_errno()
    if e in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(e, os.strerror(e), str(b))


class OutputDir:
    """A checked output folder and its temporary sibling, created now.

    ``command`` is recorded in the folder's :data:`MARKER`; an existing folder whose marker
    names the same command may be replaced. Use :meth:`commit` (or the context manager
    :func:`atomic_dir`) to put the temporary folder in place, :meth:`discard` to drop it.
    """

    def __init__(self, out, *, command: str | None = None, overwrite: bool = False, flag: str = "--out"):
        if out is None or os.fspath(out) == "":
            raise OutputError(f"{flag}: the folder name is empty")
        self.shown = show_path(out)
        self.flag = flag
        self.command = command
        self.overwrite = overwrite
        self.path = Path(os.path.abspath(os.fspath(out)))  # lexical: a/../b -> b, nothing created
        self.tmp: Path | None = None
        self.trash: Path | None = None
        self.committed = False
        self._made: list[Path] = []   # missing parents created here (removed again on failure)
        self._check_path()
        self._check_existing()
        with _lock:  # made and registered at once: a signal's cleanup_all sees all or none of it
            self._create()
            _active[self.path] = self

    def _fail(self, why: str) -> OutputError:
        return OutputError(f"{self.flag} {self.shown}: {why}")

    def _check_path(self) -> None:
        p = self.path
        cwd = Path(os.path.abspath(os.getcwd()))
        if p == Path(p.anchor) or os.path.commonpath([p, cwd]) == str(p):
            raise self._fail("is the current folder or one above it; name a folder inside it")
        if len(os.fsencode(str(p))) > PATH_MAX:
            raise self._fail(f"the path is too long ({len(os.fsencode(str(p)))} bytes; at most {PATH_MAX})")
        for part in p.parts[1:]:
            n = len(os.fsencode(part))
            if n > NAME_MAX:
                raise self._fail(f"a name in the path is too long ({n} bytes; at most {NAME_MAX} per name)")
        # Every existing ancestor must be a folder; the first missing one and those below are created later.
        for anc in reversed(p.parents):
            try:
                st = os.stat(anc)
            except FileNotFoundError:
                break
            except OSError as exc:
                raise self._fail(f"cannot use {show_path(anc)} ({exc.strerror})") from None
            if not stat.S_ISDIR(st.st_mode):
                raise self._fail(f"{show_path(anc)} is not a folder")

    def _check_existing(self) -> None:
        p = self.path
        try:
            st = os.lstat(p)
        except FileNotFoundError:
            return
        except OSError as exc:
            raise self._fail(f"cannot use it ({exc.strerror})") from None
        if stat.S_ISLNK(st.st_mode):
            raise self._fail("is a symbolic link; refusing to replace it (name the folder it points to, or another)")
        if not stat.S_ISDIR(st.st_mode):
            raise self._fail("exists and is not a folder; refusing to replace it")
        try:
            names = os.listdir(p)
        except OSError as exc:
            raise self._fail(f"cannot list it ({exc.strerror})") from None
        if not names or self.overwrite:
            return
        what = f"`ngmpc {self.command}`" if self.command else "ngmpc"
        earlier = None
        if MARKER in names:
            try:
                earlier = json.loads((p / MARKER).read_text(encoding="utf-8")).get("command", "?")
            except (OSError, ValueError, AttributeError):
                earlier = "?"
        if MARKER in names and earlier == self.command:
            return
        if earlier is not None and earlier != "?":
            raise self._fail(f"holds an earlier `ngmpc {earlier}` output, not {what}; refusing to replace it "
                             "(give --overwrite to replace the folder)")
        raise self._fail(f"exists and holds files that are not an earlier {what} output; refusing to replace "
                         "them (give --overwrite to replace the folder)")

    def _create(self) -> None:
        missing = []
        for anc in [self.path, *self.path.parents][1:]:
            if os.path.lexists(anc):
                break
            missing.append(anc)
        try:
            for anc in reversed(missing):
                try:
                    os.mkdir(anc, 0o777)
                except OSError as exc:
                    raise self._fail(f"cannot create the folder {show_path(anc)} ({exc.strerror})") from None
                self._made.append(anc)
            stem = os.fsdecode(os.fsencode(self.path.name)[:_TMP_STEM])
            try:
                self.tmp = _mkdir_unique(self.path.parent, stem, "tmp")
            except OSError as exc:
                raise self._fail(f"cannot write in {show_path(self.path.parent)} ({exc.strerror})") from None
        except BaseException:
            self._remove_made()
            raise

    def _remove_made(self) -> None:
        for anc in reversed(self._made):
            with contextlib.suppress(OSError):
                os.rmdir(anc)
        self._made = []

    def commit(self) -> None:
        """Write the marker and rename the temporary folder to ``out`` (replacing what is allowed)."""
        if self.committed or self.tmp is None:
            raise RuntimeError("output already committed or discarded")
        marker = {"command": self.command, "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        atomic_write_text(self.tmp / MARKER, json.dumps(marker) + "\n")
        with _lock:
            try:
                self._check_existing()  # what is there now (it may have changed while the command ran)
                self._rename_into_place()
            except OSError as exc:
                raise self._fail(f"cannot put the output in place ({exc.strerror})") from None
            self.committed = True
            self._made = []
        if self.trash is not None:
            _rmtree(self.trash)
        with _lock:
            self.trash = None
            _active.pop(self.path, None)

    def _rename_into_place(self) -> None:
        tmp, out = self.tmp, self.path
        try:
            os.rename(tmp, out)  # out missing or an empty folder
            self.tmp = None
            return
        except OSError as exc:
            if exc.errno not in (errno.ENOTEMPTY, errno.EEXIST):
                raise
        if _exchange(tmp, out):  # out now holds the new files, tmp the old ones
            self.trash, self.tmp = tmp, None
            return
        old = _mkdir_unique(out.parent, os.fsdecode(os.fsencode(out.name)[:_TMP_STEM]), "old")
        os.rmdir(old)
        self.trash = old  # registered first: a signal between the renames removes it
        os.rename(out, old)
        try:
            os.rename(tmp, out)
        except OSError:
            os.rename(old, out)
            self.trash = None
            raise
        self.tmp = None

    def discard(self) -> None:
        """Remove the temporary folder and any parent created for it; ``out`` is untouched."""
        with _lock:
            self._discard_locked()

    def _discard_locked(self) -> None:
        if self.tmp is not None:
            _rmtree(self.tmp)
            self.tmp = None
        if self.trash is not None:
            _rmtree(self.trash)
            self.trash = None
        if not self.committed:
            self._remove_made()
        _active.pop(self.path, None)


def reserve(out, *, command: str | None = None, overwrite: bool = False, flag: str = "--out") -> OutputDir:
    """Check ``out`` and create its temporary folder now; :func:`atomic_dir` on ``out`` then uses it."""
    return OutputDir(out, command=command, overwrite=overwrite, flag=flag)


def cleanup_all(timeout: float = 30.0) -> None:
    """Remove every registered temporary folder (for a signal handler: waits for a rename in progress)."""
    got = _lock.acquire(timeout=timeout)
    try:
        for od in list(_active.values()):
            od._discard_locked()
    finally:
        if got:
            _lock.release()


# Errors of the file system, not of the program, while the files are written: one line, not a traceback.
_WRITE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EIO, errno.EACCES, errno.EPERM, errno.EFBIG,
                 errno.ENAMETOOLONG}


@contextlib.contextmanager
def atomic_dir(out: str | Path, *, command: str | None = None, overwrite: bool = False):
    """Yield a temporary folder beside ``out``; on success it replaces ``out``.

    Uses the reservation of :func:`reserve` for ``out`` if there is one (the CLI makes it
    before the work starts), otherwise checks ``out`` now (see the module's rules). On any
    exception the temporary folder is removed and ``out`` is untouched; a full disk or a
    read-only file system while writing raises :class:`OutputError`.
    """
    key = Path(os.path.abspath(os.fspath(out))) if os.fspath(out) else None
    with _lock:
        od = _active.get(key) if key is not None else None
    if od is None:
        od = OutputDir(out, command=command, overwrite=overwrite)
    try:
        yield od.tmp
    except OSError as exc:
        od.discard()
        if exc.errno in _WRITE_ERRNOS:
            raise od._fail(f"cannot write the output ({exc.strerror}); nothing was written") from None
        raise
    except BaseException:
        od.discard()
        raise
    try:
        od.commit()
    except BaseException:
        od.discard()
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file (mode 0666 less the umask) and a rename."""
    path = Path(path)
    stem = os.fsdecode(os.fsencode(path.name)[:_TMP_STEM])
    for _ in range(100):
        tmp = path.parent / f".{stem}.{secrets.token_hex(4)}"
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
            break
        except FileExistsError:
            continue
    else:
        raise FileExistsError(errno.EEXIST, "no free temporary name", str(path.parent))
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_json(path: str | Path, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, allow_nan=False) + "\n")


def write_comparison(folder: str | Path, columns, rows) -> None:
    """``comparison.csv`` and ``comparison.md`` (a Markdown table) of ``rows`` in ``folder``."""
    import csv
    import io

    folder = Path(folder)
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows([list(columns), *rows])
    atomic_write_text(folder / "comparison.csv", buf.getvalue())
    fmt = lambda v: "n/a" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))  # noqa: E731
    md = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    md += ["| " + " | ".join(fmt(v) for v in r) + " |" for r in rows]
    atomic_write_text(folder / "comparison.md", "\n".join(md) + "\n")
