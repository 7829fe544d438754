"""Atomic output: a command's files appear all at once or not at all."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path

__all__ = ["atomic_dir", "write_json", "atomic_write_text", "write_comparison"]


@contextlib.contextmanager
def atomic_dir(out: str | Path):
    """Yield a temporary folder beside ``out``; on success it replaces ``out``.

    On any exception the temporary folder is removed and ``out`` is untouched.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    if out.exists():
        old = out.parent / f".{out.name}.old-{os.getpid()}"
        out.rename(old)
    tmp.rename(out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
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
