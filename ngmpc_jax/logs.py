"""Step logs: the CSV of measured (or run-loop) step experiments that ``ngmpc compare`` reads.

NumPy and the standard library only (the rig's logging process needs no JAX). The format,
one row per sample::

    experiment,time_s,r_mm,y_mm,u_pwm
    step_50mm,0.0,50.0,0.0,255.0
    ...

* ``experiment``: a name (printable, no comma, quote or newline); the rows of one experiment
  are consecutive, and each experiment starts from rest (``ngmpc run-loop`` resets the rig and
  the controller before each);
* ``time_s``: seconds since the experiment's start, strictly increasing within it;
* ``r_mm``: the reference fed to the controller; ``y_mm``: the measured position; ``u_pwm``:
  the valve command applied (PWM counts). All finite numbers.

:func:`write_steps_csv` writes it (numbers as the shortest repr that reads back to the same
double, so a round trip is exact) and :func:`read_steps_csv` reads it, refusing anything else
with one line naming the file, the line and the field (:class:`LogError`, a ``ConfigError``:
exit 2 on the command line).
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np

from .config import ConfigError

__all__ = ["STEPS_COLUMNS", "LogError", "read_steps_csv", "write_steps_csv", "steps_csv_text"]

STEPS_COLUMNS = ("experiment", "time_s", "r_mm", "y_mm", "u_pwm")
MAX_LOG_BYTES = 512 * 2**20   # about 8 million rows
_NUMBERS = STEPS_COLUMNS[1:]


class LogError(ConfigError):
    """A step log that cannot be read; the message is one line naming the file, line and field."""


def _name_ok(name: str) -> bool:
    return bool(name) and name.isprintable() and not any(c in name for c in ',"\r\n') and name == name.strip()


def steps_csv_text(experiments: dict) -> str:
    """The CSV text of ``{name: {"time_s": (T,), "r_mm": (T,), "y_mm": (T,), "u_pwm": (T,)}}``."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(STEPS_COLUMNS)
    for name, cols in experiments.items():
        if not _name_ok(str(name)):
            raise ValueError(f"experiment name {name!r}: printable, no comma, quote or newline")
        arrays = [np.asarray(cols[c], np.float64).reshape(-1) for c in _NUMBERS]
        n = arrays[0].size
        if any(a.size != n for a in arrays):
            raise ValueError(f"experiment {name}: columns of different lengths")
        if not all(np.all(np.isfinite(a)) for a in arrays):
            raise ValueError(f"experiment {name}: a non-finite number")
        if n > 1 and not np.all(np.diff(arrays[0]) > 0):
            raise ValueError(f"experiment {name}: time_s must increase strictly")
        for i in range(n):
            w.writerow([name] + [repr(float(a[i])) for a in arrays])
    return buf.getvalue()


def write_steps_csv(path, experiments: dict) -> None:
    """Write :func:`steps_csv_text` to ``path``."""
    Path(path).write_text(steps_csv_text(experiments))


def read_steps_csv(path) -> dict:
    """Read a step log: ``{experiment: {"time_s", "r_mm", "y_mm", "u_pwm": float64 arrays}}`` in the
    order of the file. Raises :class:`LogError` (one line) for anything but the format above."""
    path = Path(path)
    try:
        if path.is_dir():
            raise LogError(f"{path}: is a directory, expected a CSV file")
        size = path.stat().st_size
        if size > MAX_LOG_BYTES:
            raise LogError(f"{path}: {size} bytes, more than a step log may have ({MAX_LOG_BYTES})")
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise LogError(f"{path}: no such file") from None
    except UnicodeDecodeError:
        raise LogError(f"{path}: not UTF-8 text") from None
    except OSError as exc:
        raise LogError(f"{path}: cannot read ({exc.strerror or exc})") from None
    rows = csv.reader(io.StringIO(text, newline=""))
    try:
        header = next(rows)
    except StopIteration:
        raise LogError(f"{path}: empty (expected the header {','.join(STEPS_COLUMNS)})") from None
    except csv.Error as exc:
        raise LogError(f"{path}: line 1: not CSV ({exc})") from None
    if tuple(h.strip() for h in header) != STEPS_COLUMNS:
        raise LogError(f"{path}: line 1: the header must be {','.join(STEPS_COLUMNS)}, got {','.join(header)[:120]}")
    out: dict = {}
    last = None
    try:
        for row in rows:
            line = rows.line_num
            if not row:
                continue
            if len(row) != len(STEPS_COLUMNS):
                raise LogError(f"{path}: line {line}: {len(row)} fields, expected {len(STEPS_COLUMNS)}")
            name = row[0].strip()
            if not _name_ok(name):
                raise LogError(f"{path}: line {line}: experiment {row[0][:40]!r} is not a name")
            vals = []
            for col, v in zip(_NUMBERS, row[1:]):
                try:
                    x = float(v)
                except ValueError:
                    raise LogError(f"{path}: line {line}: {col} {v[:40]!r} is not a number") from None
                if not math.isfinite(x):
                    raise LogError(f"{path}: line {line}: {col} must be finite, got {v[:40]}")
                vals.append(x)
            if name != last:
                if name in out:
                    raise LogError(f"{path}: line {line}: experiment {name} continues after another one "
                                   "(its rows must be consecutive)")
                out[name] = {c: [] for c in _NUMBERS}
                last = name
            cols = out[name]
            if cols["time_s"] and not vals[0] > cols["time_s"][-1]:
                raise LogError(f"{path}: line {line}: time_s {vals[0]!r} does not increase within {name}")
            for c, x in zip(_NUMBERS, vals):
                cols[c].append(x)
    except csv.Error as exc:
        raise LogError(f"{path}: line {rows.line_num}: not CSV ({exc})") from None
    if not out:
        raise LogError(f"{path}: no samples after the header")
    return {name: {c: np.asarray(v, np.float64) for c, v in cols.items()} for name, cols in out.items()}
