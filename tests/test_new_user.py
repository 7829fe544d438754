"""Issue 20's pass over what a new user trips on: configs written like their source, the
Monte Carlo summary per distance and without float32 noise, scenarios.csv's columns, the grid's
best config, the tuner's early-stop message, and the plots' edge cases. The numbers are checked
against NumPy and tomllib, not against this code's earlier output."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from ngmpc_jax.config import (compact_toml, config_like_source, config_to_dict, load_config, parse_config,
                              plant_warnings, replace)

from .conftest import PAPER


def _same_config(text: str, cfg) -> bool:
    return config_to_dict(parse_config(tomllib.loads(text), "<t>")) == config_to_dict(cfg)


# ----------------------------------------------------------------------------------------
# A config written like its source: comments kept, only changed lines edited
# ----------------------------------------------------------------------------------------


def test_config_like_source_edits_only_the_changed_lines(paper_cfg):
    cfg = replace(paper_cfg, {"mpc.R": 0.123, "nonlinear_gain.k": 2.5, "observer.poles": [0.5, 0.6, 0.7, 0.8]})
    text = config_like_source(cfg, "# a header")
    src = PAPER.read_text().splitlines()
    got = text.splitlines()
    assert got[0] == "# a header" and got[1] == ""
    body = got[2:]
    assert len(body) == len(src)
    changed = [(a, b) for a, b in zip(src, body) if a != b]
    assert len(changed) == 3, changed
    assert any(b.startswith("R = 0.123") and b.endswith("# weight on eta; Q = C^T C") for _, b in changed)
    assert "poles = [0.5, 0.6, 0.7, 0.8]" in body and "k = 2.5" in body
    assert sum(1 for s in src if "#" in s) == sum(1 for s in body if "#" in s)   # every comment kept
    assert _same_config(text, cfg)


def test_config_like_source_adds_a_missing_key_and_falls_back_to_compact(paper_cfg, tmp_path):
    cfg = replace(paper_cfg, {"mpc.du_max": 40.0})
    text = config_like_source(cfg)
    assert "du_max = 40.0" in text and _same_config(text, cfg)
    gone = replace(load_config(PAPER), {"mpc.R": 0.2})
    import dataclasses

    gone = dataclasses.replace(gone, source=str(tmp_path / "deleted.toml"))
    compact = config_like_source(gone, "# h")
    assert compact == compact_toml(config_to_dict(gone), "# h")
    assert _same_config(compact, gone)
    # one line per key: the plant matrix on one line, not one number per line
    assert sum(1 for s in compact.splitlines() if s.startswith("Ap = [[")) == 1
    assert all(s == "" or s.startswith(("#", "[")) or " = " in s for s in compact.splitlines())


def test_supply_pressure_on_the_arx_plant_is_warned_about(paper_cfg):
    assert plant_warnings(paper_cfg) == []
    w = plant_warnings(replace(paper_cfg, {"plant.supply_pressure_MPa": 0.4}))
    assert len(w) == 1 and "plant.supply_pressure_MPa" in w[0] and "no effect on the ARX plant" in w[0]
