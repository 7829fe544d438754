"""SIGINT and SIGTERM for the ``ngmpc`` console command: one line, exit 130 / 143, nothing left behind.

The command runs in a worker thread while the main thread waits in short joins, so a
signal is handled at once even while XLA computes. The handler removes every registered
temporary output folder (:func:`ngmpc_jax.io.cleanup_all`), flushes stdout and stderr,
prints ``<label>: interrupted (SIGINT)`` and leaves with :func:`os._exit`: no interpreter
teardown runs while XLA's threads are alive (that teardown crashed with SIGSEGV after
Ctrl-C). A signal the process inherited as ignored (``nohup``, a shell's background job)
stays ignored. Only for a real process: :func:`ngmpc_cli.main.main` called with an argument list
(as the tests do) runs in the caller's thread and keeps Python's own KeyboardInterrupt.
"""

from __future__ import annotations

import os
import signal
import sys
import threading

__all__ = ["run_guarded", "EXIT_CODES"]

EXIT_CODES = {signal.SIGINT: 130, signal.SIGTERM: 143}   # 128 + the signal number, as a shell reports it
_label = ["ngmpc"]


def set_label(label: str) -> None:
    """The prefix of the interruption line (``ngmpc tune`` once the command is known)."""
    _label[0] = label


def _abort(signum, _frame) -> None:
    for s in EXIT_CODES:  # a second Ctrl-C while cleaning up must not interrupt the cleanup
        signal.signal(s, signal.SIG_IGN)
    try:
        from ngmpc_jax.io import cleanup_all

        cleanup_all()
    finally:
        for f in (sys.stdout, sys.stderr):
            try:
                f.flush()
            except Exception:  # noqa: BLE001  (a closed or broken stream: nothing more to do)
                pass
        try:
            os.write(2, f"{_label[0]}: interrupted ({signal.Signals(signum).name})\n".encode())
        finally:
            os._exit(EXIT_CODES[signum])


def run_guarded(fn, label: str = "ngmpc"):
    """``fn()`` in a worker thread; SIGINT / SIGTERM end the process as the module says.

    Returns what ``fn`` returns and re-raises what it raises (in the main thread).
    """
    set_label(label)
    previous = {s: signal.signal(s, _abort) for s in EXIT_CODES if signal.getsignal(s) is not signal.SIG_IGN}
    result: dict = {}

    def target():
        try:
            result["value"] = fn()
        except BaseException as exc:  # noqa: BLE001  (re-raised in the main thread below)
            result["error"] = exc

    worker = threading.Thread(target=target, name="ngmpc-command", daemon=True)
    try:
        worker.start()
        while worker.is_alive():
            worker.join(0.05)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    if "error" in result:
        raise result["error"]
    return result["value"]
