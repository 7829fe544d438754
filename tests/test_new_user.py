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
from ngmpc_jax.metrics import FAILURE_REASONS, METRIC_NAMES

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


def test_config_like_source_writes_an_inline_table_over_default_sub_tables():
    # the grid's axes given inline (as `ngmpc grid --set tuning.grid={...}` does): written as one line
    cfg = load_config(PAPER, ["tuning.grid={k = [4.0, 12.0], e_max = [0.05, 0.1, 0.2]}", "tuning.n_plants=2"])
    text = config_like_source(cfg)
    assert "# weight on eta; Q = C^T C" in text and _same_config(text, cfg)
    assert sum(1 for s in text.splitlines() if s.startswith("grid = {")) == 1


def test_supply_pressure_on_the_arx_plant_is_warned_about(paper_cfg):
    assert plant_warnings(paper_cfg) == []
    w = plant_warnings(replace(paper_cfg, {"plant.supply_pressure_MPa": 0.4}))
    assert len(w) == 1 and "plant.supply_pressure_MPa" in w[0] and "no effect on the ARX plant" in w[0]


# ----------------------------------------------------------------------------------------
# Monte Carlo: per-distance percentiles, float32 noise, the CSV's columns
# ----------------------------------------------------------------------------------------


def _fake_result(kind="arx", dtype="float32", n=40, seed=3):
    from ngmpc_jax.config import LINEAR_ONLY_FAMILIES, PHYSICS_ONLY_FAMILIES
    from ngmpc_jax.scenarios import ScenarioSet
    from tuning.montecarlo import MonteCarloResult

    rng = np.random.default_rng(seed)
    dist = np.array([50.0, 100.0, 150.0])
    metrics = {m: rng.uniform(0, 10, (n, 3)).astype(np.float32).astype(np.float64) for m in METRIC_NAMES}
    metrics["settling_time_s"][0, 1] = np.nan
    fams = list(LINEAR_ONLY_FAMILIES)[:2] + list(PHYSICS_ONLY_FAMILIES)[:1] + ["delay"]
    scen = ScenarioSet(0, n, {f: rng.uniform(size=n) for f in fams}, rng.uniform(0.9, 0.99, n))
    reasons = {r: np.zeros(n, bool) for r in FAILURE_REASONS}
    reasons["overshoot"][:3] = True
    reasons["hunting"][2:5] = True
    return MonteCarloResult(scen, dist, metrics, reasons, {}, 1.0, 1, 100, dtype, kind), fams


def test_summary_percentiles_per_distance_against_numpy():
    from tuning.montecarlo import summarise

    res, _ = _fake_result()
    s = summarise(res, controller="ng-cmpc", config="x", package_version="0")
    x = res.metrics["settling_time_s"]
    for j, d in enumerate(("50", "100", "150")):
        col = x[:, j][np.isfinite(x[:, j])]
        got = s["metrics_by_distance"][d]["settling_time_s"]
        assert got["n"] == col.size
        for q in (5, 50, 95):
            assert got[f"p{q}"] == pytest.approx(np.percentile(col, q), rel=1e-5)   # 6 significant digits
    pooled = x[np.isfinite(x)]
    assert s["metrics"]["settling_time_s"]["p50"] == pytest.approx(np.median(pooled), rel=1e-5)
    assert s["failures"]["overshoot"] == 3 and s["failures"]["hunting"] == 3
    assert s["failure_rate"] == pytest.approx(5 / 40)   # 5 scenarios failed, 6 reasons


def test_float32_values_are_written_without_noise():
    from tuning.montecarlo import shown

    v = float(np.float32(0.45))
    assert v == 0.44999998807907104
    assert shown(v, "float32") == 0.45 and repr(shown(v, "float32")) == "0.45"
    assert shown(float(np.float32(97 * np.float32(0.01))), "float32") == 0.97
    assert shown(v, "float64") == v
    assert shown(float("nan"), "float32") != shown(float("nan"), "float32")   # still NaN


@pytest.mark.parametrize("kind", ["arx", "physics"])
def test_scenarios_csv_has_only_the_families_that_act_on_the_plant(kind):
    import csv
    import io

    from ngmpc_jax.config import LINEAR_ONLY_FAMILIES, PHYSICS_ONLY_FAMILIES
    from tuning.montecarlo import scenarios_csv

    res, fams = _fake_result(kind)
    rows = list(csv.reader(io.StringIO(scenarios_csv(res))))
    head = rows[0]
    idle = LINEAR_ONLY_FAMILIES if kind == "physics" else PHYSICS_ONLY_FAMILIES
    assert "delay" in head and not any(f in head for f in idle)
    assert ("plant_max_pole" in head) == (kind == "arx")
    assert len(rows) == res.scenarios.n + 1 and all(len(r) == len(head) for r in rows)
    i = head.index("settling_time_s@150")
    assert float(rows[2][i]) == pytest.approx(res.metrics["settling_time_s"][1, 2], rel=1e-6)


# ----------------------------------------------------------------------------------------
# Grid: the best point, whether it is on the front, and best.toml
# ----------------------------------------------------------------------------------------


def _grid(paper_cfg):
    from tuning.grid import GridResult

    k = np.array([1.0, 2.0, 3.0, 4.0])
    cols = {"k": k, "objective": np.array([1.0, 2.0, 3.0, 4.0]),
            "settling_p95_s": np.array([2.0, 1.0, 3.0, 0.5]), "overshoot_p95_pct": np.array([1.0, 0.5, 1.0, 3.0]),
            "failure_rate": np.array([0.1, 0.0, 0.2, 0.0])}
    X = np.stack([cols[c] for c in ("settling_p95_s", "overshoot_p95_pct", "failure_rate")], 1)
    front = np.array([not np.any(np.all(X <= X[i], 1) & np.any(X < X[i], 1)) for i in range(4)])
    return GridResult(["k"], cols, front, ("settling_p95_s", "overshoot_p95_pct", "failure_rate"), 4, 10, 1.0, "grid")


def test_grid_best_point_off_the_front_is_said_and_written(paper_cfg, tmp_path):
    from tuning.grid import best_config, dominated_by, summary_line

    res = _grid(paper_cfg)
    assert res.front.tolist() == [False, True, False, True]
    assert dominated_by(res, 0) == 1            # point 1 beats point 0 on all three criteria
    line = summary_line(res, "out")
    assert "not on the Pareto front" in line and "k = 2 beats it" in line and "best.toml" in line
    best = best_config(res, paper_cfg)
    assert best.nonlinear_gain.k == 1.0 and best.mpc.R == paper_cfg.mpc.R


# ----------------------------------------------------------------------------------------
# Tuner and report texts
# ----------------------------------------------------------------------------------------


def test_early_stop_and_failure_texts():
    from tuning.report import TERM_MEANING, _reasons
    from tuning.tune import optimiser_settings
    from tuning.tuner import early_stop_text

    s = optimiser_settings(load_config(PAPER))
    t = early_stop_text(7, s)
    assert f"after 7 of {s.steps} steps" in t and str(s.patience) in t and "tuning.patience" in t
    assert _reasons({"unstable": 0, "overshoot": 3, "hunting": 1}) == "overshoot 3, hunting 1"
    assert _reasons({"unstable": 0}) == "none"
    assert {"rho", "rho_knl"} <= set(TERM_MEANING)


# ----------------------------------------------------------------------------------------
# Plots: edge cases draw something readable (the images were looked at for issue 20)
# ----------------------------------------------------------------------------------------


def test_plots_edge_cases(tmp_path):
    from ngmpc_jax.plotting import plot_failures, plot_histograms, plot_loss

    res, _ = _fake_result()
    m = dict(res.metrics)
    m["max_abs_u_pwm"] = np.full_like(m["max_abs_u_pwm"], 255.0)
    plot_histograms(tmp_path / "h.png", m, METRIC_NAMES, "t", distances=res.distances_mm)
    plot_failures(tmp_path / "f0.png", {r: 0 for r in FAILURE_REASONS}, 40, "none")
    plot_failures(tmp_path / "f1.png", {r: int(res.reasons[r].sum()) for r in FAILURE_REASONS}, 40, "some", failed=5)
    losses = np.vstack([np.linspace(10, 1, 50), np.geomspace(10, 1e8, 50), np.linspace(12, 2, 50)]).T
    plot_loss(tmp_path / "l.png", losses, 0, "loss")
    for f in ("h", "f0", "f1", "l"):
        assert (tmp_path / f"{f}.png").stat().st_size > 5000


# ----------------------------------------------------------------------------------------
# --gains takes a gains.json too
# ----------------------------------------------------------------------------------------


def test_gains_flag_takes_an_exported_gain_file(paper_cfg, tmp_path, capsys):
    import json

    from ngmpc_cli.main import main
    from ngmpc_jax.experiment import controller_params

    out = tmp_path / "exp"
    assert main(["export", str(PAPER), "--out", str(out), "--set", "nonlinear_gain.k=6.0", "--set", "mpc.R=0.2"]) == 0
    doc = json.loads((out / "gains.json").read_text())
    p = controller_params(paper_cfg, "ng-cmpc", str(out / "gains.json"))
    assert float(p.k) == doc["nonlinear_gain"]["k"] == 6.0 and float(p.R) == doc["mpc"]["R"] == 0.2
    np.testing.assert_array_equal(np.asarray(p.poles), doc["observer"]["poles"])
    bad = tmp_path / "bad.json"
    bad.write_text((out / "gains.json").read_text().replace('"k": 6.0', '"k": 7.0', 1))
    capsys.readouterr()
    rc = main(["montecarlo", str(PAPER), "--gains", str(bad), "--n", "4", "--out", str(tmp_path / "mc"),
               "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "bad.json" in err and "Traceback" not in err
    assert not (tmp_path / "mc").exists()


# ----------------------------------------------------------------------------------------
# tune --controller cmpc: NG-CMPC with k = 0, k and e_max not tuned
# ----------------------------------------------------------------------------------------


def test_cmpc_tuning_config_runs_as_cmpc(paper_cfg):
    from ngmpc_jax.config import ConfigError
    from ngmpc_jax.experiment import simulate
    from tuning.tune import cmpc_config

    c = cmpc_config(paper_cfg)
    assert c.nonlinear_gain.k == 0.0 and set(c.tuning.tuned) == set(paper_cfg.tuning.tuned) - {"k", "e_max"}
    a = simulate(c, controller="ng-cmpc", distances_mm=[50.0])["results"][0]
    b = simulate(paper_cfg, controller="cmpc", distances_mm=[50.0])["results"][0]
    assert a["rise_time_s"] == b["rise_time_s"] and a["overshoot_pct"] == b["overshoot_pct"]
    with pytest.raises(ConfigError, match="tuning.tuned"):
        cmpc_config(replace(paper_cfg, {"tuning.tuned": ["k", "e_max"]}))


def test_every_flag_has_help():
    import argparse

    from ngmpc_cli.main import _build_parser

    sub = next(a for a in _build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    missing = [(name, b.option_strings) for name, p in sub.choices.items() for b in p._actions if not b.help]
    assert missing == []
