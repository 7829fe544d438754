"""A config written as TOML text that keeps its source's comments and layout.

``ngmpc tune`` (``tuned.toml``), ``ngmpc grid`` (``best.toml``) and ``ngmpc reproduce-paper``
(``paper_calibrated.toml``) write a config that differs from the one they read in a few
values. :func:`config_like_source` edits the source file's text in place for exactly the
values that differ (one line each, trailing comments kept; a key the file lacks is added to
its section) and checks the result: it must parse to the same config as the one to write. If
it does not (the source is gone, or a changed value sits in a form this editor does not
rewrite), the whole config is written by :func:`compact_toml` instead: one line per key,
arrays and tables inline, not one number per line.
"""

from __future__ import annotations

import json
import math
import re
import tomllib
from pathlib import Path

__all__ = ["compact_toml", "config_like_source", "format_value"]

_KEY = re.compile(r"^(\s*)([A-Za-z0-9_-]+)(\s*=\s*)(.*)$")


def format_value(v) -> str:
    """One TOML value on one line: numbers as the shortest repr, arrays and tables inline."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"cannot write a non-finite number {v} in TOML for a config")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(format_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {format_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {type(v).__name__} in TOML")


def _is_leaf_table(d: dict) -> bool:
    return all(not isinstance(v, dict) for v in d.values())


def compact_toml(raw: dict, header: str = "") -> str:
    """``raw`` (sections of a config dict) as TOML: a table per section, sub-tables of sub-tables as
    headers, everything else one line per key."""
    out = [header.rstrip("\n")] if header else []

    def table(name: str, d: dict) -> None:
        out.append(f"\n[{name}]" if out else f"[{name}]")
        deeper = []
        for k, v in d.items():
            if isinstance(v, dict) and not _is_leaf_table(v):
                deeper.append((k, v))
            else:
                out.append(f"{k} = {format_value(v)}")
        for k, v in deeper:
            table(f"{name}.{k}", v)

    for name, sec in raw.items():
        table(name, sec)
    return "\n".join(out) + "\n"


def _leaves(d: dict, path=()):
    for k, v in d.items():
        if isinstance(v, dict) and v and not (len(path) >= 1 and _is_leaf_table(v)):
            yield from _leaves(v, path + (k,))
        else:
            yield path + (k,), v


def _split_comment(text: str) -> tuple[str, str]:
    """``(value, '  # comment')`` of the text after ``=`` (no ``#`` inside a string counts)."""
    quote = None
    for i, c in enumerate(text):
        if quote:
            if c == quote:
                quote = None
        elif c in "\"'":
            quote = c
        elif c == "#":
            j = i
            while j > 0 and text[j - 1] in " \t":
                j -= 1
            return text[:j], text[j:]
    return text.rstrip(), ""


def _balanced(text: str) -> bool:
    depth, quote = 0, None
    for c in text:
        if quote:
            if c == quote:
                quote = None
        elif c in "\"'":
            quote = c
        elif c in "[{":
            depth += 1
        elif c in "]}":
            depth -= 1
        elif c == "#":
            break
    return depth <= 0


_DELETE = object()


def _edit(lines: list[str], path: tuple, value, note: str | None = None) -> bool:
    """Set ``path`` (section..., key) to ``value`` in ``lines`` (remove it for ``_DELETE``); False if this
    editor cannot. ``note`` replaces the line's comment (which described the old value)."""
    section, key = ".".join(path[:-1]), path[-1]
    current, last_key, found_header = None, None, None
    for i, line in enumerate(lines):
        s = line.strip()
        if s.startswith("[") and not s.startswith("[["):
            current = s[1:s.index("]")].strip() if "]" in s else None
            if current == section:
                found_header, last_key = i, i
            continue
        if current != section:
            continue
        m = _KEY.match(line)
        if not m:
            continue
        last_key = i
        if m.group(2) != key:
            continue
        end = i
        while not _balanced("\n".join(lines[i:end + 1]).split("=", 1)[1]) and end + 1 < len(lines):
            end += 1
        if value is _DELETE:
            del lines[i:end + 1]
            return True
        old_value, comment = _split_comment(lines[end] if end > i else m.group(4))
        if note is not None:
            comment = " # " + note
        new = f"{m.group(1)}{key}{m.group(3)}{format_value(value)}"
        if comment:   # keep the comment's column where the new value leaves room
            column = len(line) - len(m.group(4)) + len(old_value) + (len(comment) - len(comment.lstrip()))
            new += " " * max(1 if end == i else 2, column - len(new)) + comment.lstrip()
        lines[i:end + 1] = [new]
        return True
    if value is _DELETE:
        return False
    if found_header is not None:
        lines.insert(last_key + 1, f"{key} = {format_value(value)}")
        return True
    if len(path) == 2:
        lines += ["", f"[{section}]", f"{key} = {format_value(value)}"]
        return True
    return False


def config_like_source(cfg, header: str = "", source_text: str | None = None, note: str | None = None) -> str:
    """``cfg`` as TOML text: its source file (``cfg.source``, or ``source_text``) edited for the values
    that differ, comments kept (on the edited lines: ``note``, where given), after ``header``;
    :func:`compact_toml` if that cannot be done."""
    from .parse import parse_config
    from .toml_io import config_to_dict

    want = config_to_dict(cfg)
    try:
        text = source_text if source_text is not None else Path(cfg.source).read_text(encoding="utf-8")
        have = config_to_dict(parse_config(tomllib.loads(text), cfg.source))
        old = dict(_leaves(have))
        lines = text.splitlines()
        new_leaves = dict(_leaves(want))
        gone = [p for p in old if p not in new_leaves   # not under a table written whole (an inline table)
                and not any(p[:i] in new_leaves for i in range(1, len(p)))]
        for path, v in list(new_leaves.items()) + [(p, _DELETE) for p in gone]:
            if v is _DELETE or path not in old or old[path] != v:
                if not _edit(lines, path, v, note):
                    raise ValueError(f"cannot edit {'.'.join(path)}")
        new = "\n".join(lines) + "\n"
        if config_to_dict(parse_config(tomllib.loads(new), cfg.source)) != want:
            raise ValueError("the edited text is not the config")
        return (header.rstrip("\n") + "\n\n" if header else "") + new
    except (OSError, ValueError, TypeError, tomllib.TOMLDecodeError):   # ConfigError is a ValueError
        return compact_toml(want, header)
