"""Values of a config: scalars, vectors, matrices, pairs, names and distributions, and the rules
of the schema's metadata (:func:`rule_text`). Each function takes the field's name for the message."""

from __future__ import annotations

import functools
import math
import re
from typing import Any

from .schema import DISTRIBUTIONS, ConfigError, Distribution

def _fmt(v: Any) -> str:
    if isinstance(v, str):
        return repr(v)
    if isinstance(v, float) and v.is_integer() and abs(v) < 1e15:
        return str(int(v)) if not math.isnan(v) else "nan"
    return str(v)


def _plain(v: Any) -> Any:
    """Tuples (and arrays) as lists, as TOML gives them (also inside lists and tables)."""
    if isinstance(v, (tuple, list)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if hasattr(v, "tolist") and not isinstance(v, (int, float, bool, str)):
        return v.tolist()
    return v


def _number(field: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{field} must be a number, got {_fmt(v)}")
    v = float(v)
    if not math.isfinite(v):
        raise ConfigError(f"{field} must be finite, got {v}")
    return v


def _integer(field: str, v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{field} must be an integer, got {_fmt(v)}")
    if isinstance(v, float) and (not math.isfinite(v) or not v.is_integer()):
        raise ConfigError(f"{field} must be an integer, got {_fmt(v)}")
    return int(v)


def _boolean(field: str, v: Any) -> bool:
    if not isinstance(v, bool):
        raise ConfigError(f"{field} must be true or false, got {_fmt(v)}")
    return v


def _vector(field: str, v: Any, length: int | None = None) -> tuple[float, ...]:
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        v = [v]
    if not isinstance(v, list):
        raise ConfigError(f"{field} must be a list of numbers, got {_fmt(v)}")
    # Accept a column written as [[a], [b], ...].
    if v and all(isinstance(row, list) and len(row) == 1 for row in v):
        v = [row[0] for row in v]
    out = tuple(_number(f"{field}[{i}]", x) for i, x in enumerate(v))
    if length is not None and len(out) != length:
        raise ConfigError(f"{field} must have {length} entries, got {len(out)}")
    return out


def _matrix(field: str, v: Any) -> tuple[tuple[float, ...], ...]:
    if not isinstance(v, list) or not v or not all(isinstance(r, list) for r in v):
        raise ConfigError(f"{field} must be a non-empty list of rows, got {_fmt(v)}")
    rows = tuple(_vector(f"{field}[{i}]", r) for i, r in enumerate(v))
    n = len(rows)
    for i, r in enumerate(rows):
        if len(r) != n:
            raise ConfigError(f"{field} must be square ({n} x {n}), row {i} has {len(r)} entries")
    return rows


def _check(cond: bool, field: str, rule: str, value: Any) -> None:
    if not cond:
        raise ConfigError(f"{field} must be {rule}, got {_fmt(value)}")


def _known(sec: dict, field: str, known) -> None:
    for key in sec:
        if key not in known:
            raise ConfigError(f"{field}.{key} is not a known key (known: {', '.join(sorted(known))})")


def _require(sec: dict, section: str, key: str) -> Any:
    if key not in sec:
        raise ConfigError(f"{section}.{key} is missing")
    return sec[key]


# ----------------------------------------------------------------------------- rules of the metadata


def _num(t: str) -> float:
    base, _, power = t.partition("^")
    return float(base) ** int(power) if power else float(base)


@functools.lru_cache(maxsize=None)
def _predicate(rule: str):
    """``(test, text)`` of a rule string (see :mod:`ngmpc_jax.config.schema`)."""
    m = re.fullmatch(r"(>=|>|<=|<) (\S+)", rule)
    if m:
        op, x = m.group(1), _num(m.group(2))
        test = {">=": lambda v: v >= x, ">": lambda v: v > x, "<=": lambda v: v <= x, "<": lambda v: v < x}[op]
        return test, rule
    m = re.fullmatch(r"([\[(])(\S+), (\S+)([\])])", rule)
    if not m:
        raise ValueError(f"not a rule: {rule!r}")
    lo, hi = _num(m.group(2)), _num(m.group(3))
    lo_ok = (lambda v: v >= lo) if m.group(1) == "[" else (lambda v: v > lo)
    hi_ok = (lambda v: v <= hi) if m.group(4) == "]" else (lambda v: v < hi)
    return (lambda v: lo_ok(v) and hi_ok(v)), f"in {rule}"


def rule_text(m: dict, pair: bool = False) -> str:
    """What a value must be, as the error message says it."""
    rule = m["rule"]
    if isinstance(rule, tuple):
        text = " or ".join(repr(a) for a in rule)
    else:
        text = m["say"] or _predicate(rule)[1]
        if pair:
            text = f"[low, high] with low {rule}" if rule[0] in "<>" else f"[low, high] inside {rule}"
    if m["show_unit"] and m["unit"]:
        text += " " + m["unit"]
    if m["why"]:
        text += f" ({m['why']})"
    return text


def _ruled(key: str, x: Any, m: dict) -> None:
    if m["rule"] is not None:
        _check(_predicate(m["rule"])[0](x), key, rule_text(m), x)


def _int_list(key: str, v: Any, m: dict) -> tuple[int, ...]:
    v = [v] if isinstance(v, int) and not isinstance(v, bool) else v
    if not isinstance(v, list) or not v:
        raise ConfigError(f"{key} must be a non-empty list of {m['unit'] or 'integers'}, got {_fmt(v)}")
    return tuple(_integer(f"{key}[{i}]", x) for i, x in enumerate(v))


def _pair(key: str, v: Any) -> tuple[float, float]:
    b = _vector(key, v)
    if len(b) != 2:
        raise ConfigError(f"{key} must be [low, high], got {_fmt(list(v)) if isinstance(v, list) else _fmt(v)}")
    _check(b[0] < b[1], key, "[low, high] with low < high", list(b))
    return b


def _names(key: str, v: Any, allowed: tuple[str, ...]) -> tuple[str, ...]:
    v = [v] if isinstance(v, str) else v
    if not isinstance(v, list) or not v:
        raise ConfigError(f"{key} must be a non-empty list of parameter names, got {_fmt(v)}")
    for name in v:
        if name not in allowed:
            raise ConfigError(f"{key}: {_fmt(name)} is not tunable (tunable: {', '.join(allowed)})")
    if len(set(v)) != len(v):
        raise ConfigError(f"{key} must not repeat a parameter")
    return tuple(n for n in allowed if n in v)


def _distribution(field: str, v: Any, lower: float, integer: bool) -> Distribution:
    num = _integer if integer else _number

    def bounded(f: str, x: Any) -> float:
        x = num(f, x)
        _check(x >= lower, f, f">= {_fmt(lower)}", x)
        return float(x)

    if not isinstance(v, dict):
        return Distribution("fixed", value=bounded(field, v))
    kind = v.get("dist", "fixed")
    if not isinstance(kind, str) or kind not in DISTRIBUTIONS:   # a list or table would not even hash
        raise ConfigError(f"{field}.dist must be one of {', '.join(DISTRIBUTIONS)}, got {_fmt(kind)}")
    for key in v:
        if key != "dist" and key not in DISTRIBUTIONS[kind]:
            raise ConfigError(f"{field}.{key} is not a parameter of a {kind} distribution "
                              f"(parameters: {', '.join(sorted(DISTRIBUTIONS[kind]))})")
    if integer and kind in ("normal", "lognormal"):
        raise ConfigError(f"{field}.dist must be fixed, uniform or choice for an integer family, got {kind!r}")
    if kind == "fixed":
        return Distribution("fixed", value=bounded(f"{field}.value", _require(v, field, "value")))
    if kind == "uniform":
        lo = bounded(f"{field}.low", _require(v, field, "low"))
        hi = bounded(f"{field}.high", _require(v, field, "high"))
        _check(lo <= hi, f"{field}.low", f"<= {field}.high ({_fmt(hi)})", lo)
        return Distribution("uniform", low=lo, high=hi)
    if kind in ("normal", "lognormal"):
        spread = "std" if kind == "normal" else "sigma"
        mean = _number(f"{field}.mean", _require(v, field, "mean"))
        s = _number(f"{field}.{spread}", _require(v, field, spread))
        _check(s >= 0, f"{field}.{spread}", ">= 0", s)
        if kind == "lognormal":
            _check(lower <= 0, f"{field}.dist", "a distribution whose draws respect the family's bounds", kind)
        return Distribution(kind, mean=mean, **{spread: s})
    vals = _require(v, field, "values")
    if not isinstance(vals, list) or not vals:
        raise ConfigError(f"{field}.values must be a non-empty list, got {_fmt(vals)}")
    values = tuple(bounded(f"{field}.values[{i}]", x) for i, x in enumerate(vals))
    p = v.get("p")
    if p is None:
        probs = tuple(1.0 / len(values) for _ in values)
    else:
        probs = _vector(f"{field}.p", p, len(values))
        for i, x in enumerate(probs):
            _check(0.0 <= x <= 1.0, f"{field}.p[{i}]", "in [0, 1]", x)
        _check(abs(sum(probs) - 1.0) < 1e-9, f"{field}.p", "summing to 1", round(sum(probs), 12))
    return Distribution("choice", values=values, p=tuple(probs))


