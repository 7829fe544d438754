"""Configs in and out: reading a TOML file, ``--set`` overrides, the config as a dict, edits.

* :func:`load_config`: read (one-line errors for a missing file, a directory, text that is not
  UTF-8, a file too large, a TOML syntax error), override, validate;
* :func:`apply_overrides`: ``section.key=VALUE`` and ``section.table.key=VALUE`` (``--set``);
* :func:`config_to_dict` and :func:`config_to_toml`: a validated config as a TOML-ready dict or text;
* :func:`replace`: a validated config with values changed by dotted keys, validated again:
  the one way to edit a config (``config -> dict -> edit -> parse``).
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path
from typing import Any

from .parse import parse_config
from .values import _plain
from .schema import CONFIG_MAX_BYTES, DISTRIBUTIONS, SECTIONS, Config, ConfigError, Distribution, TuningConfig

__all__ = ["load_config", "apply_overrides", "config_to_dict", "config_to_toml", "replace"]


def load_config(path: str | Path, overrides: list[str] | None = None) -> Config:
    """Read, override (``section.key=VALUE``) and validate a TOML config file."""
    shown = _show(path)
    if str(path) == "":
        raise ConfigError("the config file name is empty")
    path = Path(path)
    try:
        with open(path, "rb") as f:
            data = f.read(CONFIG_MAX_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError(f"{shown}: no such config file") from None
    except IsADirectoryError:
        raise ConfigError(f"{shown}: is a directory, expected a TOML config file") from None
    except OSError as exc:
        raise ConfigError(f"{shown}: cannot read ({exc.strerror})") from None
    if len(data) > CONFIG_MAX_BYTES:
        raise ConfigError(f"{shown}: larger than {CONFIG_MAX_BYTES // 2**20} MiB, not a config file")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{shown}: not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start}); "
                          "a TOML config must be UTF-8") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{shown}: TOML syntax error: {exc}") from None
    except RecursionError:
        raise ConfigError(f"{shown}: TOML syntax error: arrays or tables nested too deeply") from None
    raw = apply_overrides(raw, overrides or [])
    return parse_config(raw, source=str(path))


def _show(p) -> str:
    """A path for a one-line message: as given, or escaped if it holds a control character."""
    s = str(p)
    return s if s.isprintable() else repr(s)[1:-1]


def apply_overrides(raw: dict, overrides: list[str]) -> dict:
    """Return a copy of ``raw`` with ``section.key=VALUE`` overrides (VALUE in TOML syntax); a sub-table's
    key is ``section.table.key`` (``tuning.weights.overshoot=3``). ``raw`` is not changed."""
    out = dict(raw)   # _set_dotted copies each table it enters
    for item in overrides:
        if "\n" in item or "\r" in item:
            raise ConfigError(f"--set {item!r}: the value must be one line (a single TOML value)")
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected section.key=VALUE")
        lhs, rhs = item.split("=", 1)
        parts = [p.strip() for p in lhs.split(".")]
        if len(parts) < 2 or not all(parts):
            raise ConfigError(f"--set {item!r}: the field must be section.key (or section.table.key)")
        try:
            table = tomllib.loads(f"v = {rhs.strip()}")
        except tomllib.TOMLDecodeError:
            # A bare word is taken as a string, so --set experiment.dtype=float32 works.
            table = {"v": rhs.strip()}
        except RecursionError:
            raise ConfigError(f"--set {lhs.strip()}: the value is nested too deeply") from None
        if set(table) != {"v"}:  # one value, nothing smuggled in after it
            raise ConfigError(f"--set {item!r}: VALUE must be a single TOML value")
        _set_dotted(out, parts, table["v"], lambda path: f"--set {item!r}: {path} is not a section")
    return out


def _set_dotted(raw: dict, parts: list[str], value: Any, not_a_table) -> None:
    """``raw[p0][p1]...[pn] = value``, creating missing tables and copying each one on the way, so that
    tables shared with the caller are not changed; ``not_a_table(path)`` is the message where a part of
    the path holds a value, not a table."""
    table = raw
    for i, part in enumerate(parts[:-1]):
        sub = table.get(part, {})
        if not isinstance(sub, dict):
            raise ConfigError(not_a_table(".".join(parts[:i + 1])))
        table[part] = table = dict(sub)
    table[parts[-1]] = value


def config_to_dict(cfg: Config) -> dict:
    """The config as a plain TOML-ready dictionary (optional keys left out when unset)."""
    out: dict[str, dict] = {}
    for name in SECTIONS:
        if name == "perturbations":
            pc = cfg.perturbations
            sec = {"pwm_quantise": pc.pwm_quantise, "end_stops": pc.end_stops}
            for fam, dist in pc.families:
                sec[fam] = _distribution_to_dict(dist)
            out[name] = sec
            continue
        if name == "tuning":
            out[name] = _tuning_to_dict(cfg.tuning)
            continue
        sec = {k: _plain(v) for k, v in dataclasses.asdict(getattr(cfg, name)).items() if v is not None}
        if name == "anti_hunting" and getattr(cfg, name) == type(getattr(cfg, name))():
            continue  # [anti_hunting] at its defaults (off) is left out: the paper's controller
        if sec or name != "safety":  # [safety] with every range derived from the stroke is left out
            out[name] = sec
    return out


def _tuning_to_dict(t: TuningConfig) -> dict:
    sec = {f.name: _plain(getattr(t, f.name)) for f in dataclasses.fields(t)
           if f.name not in ("weights", "grid") and getattr(t, f.name) is not None}
    sec["weights"] = dataclasses.asdict(t.weights)
    g = t.grid
    grid: dict[str, Any] = {"mode": g.mode, "samples": g.samples, "seed": g.seed, "chunk_size": g.chunk_size}
    for a in g.axes:
        grid[a.name] = (_plain(a.values) if a.values is not None
                        else {"low": a.low, "high": a.high, "n": a.n, "scale": a.scale})
    sec["grid"] = grid
    return sec


def _distribution_to_dict(d: Distribution) -> dict:
    return {"dist": d.dist, **{k: _plain(getattr(d, k)) for k in DISTRIBUTIONS[d.dist]}}


def config_to_toml(cfg: Config, header: str = "") -> str:
    """``header`` followed by the config as TOML text (:func:`config_to_dict`)."""
    import tomli_w

    return header + tomli_w.dumps(config_to_dict(cfg))


def replace(cfg: Config, edits: dict[str, Any]) -> Config:
    """``cfg`` with the values of ``edits`` (dotted key -> value), validated again.

    Keys are ``section.key`` (``"mpc.R"``, ``"observer.poles"``) or deeper for sub-tables
    (``"tuning.weights.itae"``, ``"tuning.grid.k"``); values may be numbers, tuples, lists,
    NumPy or JAX arrays, or tables (dicts). A key the schema does not know, or a value its rules
    refuse, raises :class:`ConfigError` naming the key.
    """
    raw = config_to_dict(cfg)
    for dotted, value in edits.items():
        parts = str(dotted).split(".")
        if len(parts) < 2 or not all(parts):
            raise ConfigError(f"{dotted}: expected section.key")
        if parts[0] not in SECTIONS:
            raise ConfigError(f"{dotted}: unknown section [{parts[0]}] (known: {', '.join(SECTIONS)})")
        _set_dotted(raw, parts, _plain(value), lambda path: f"{dotted}: {path} is not a table")
    return parse_config(raw, source=cfg.source)
