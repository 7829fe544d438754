"""ngmpc calibrate from a rig's step log (the trajectory format of ngmpc compare), on logs with a
known truth: a physics rig with other valve and friction parameters than configs/physics.toml, and
the linear model with a known drive gain, dead-zone and delay per experiment. The logs carry
encoder quantisation (0.01 mm) and noise (0.005 mm); each holds an extending move from 0 and a
retract move from 120 mm. The physics fit's calibrated config is then checked by ngmpc compare,
which simulates through ngmpc simulate, not through the calibration's batched rollout. The linear
model's log is made by the same rollout and perturbation path the fit searches (tested against a
plain NumPy plant in tests/test_perturbations.py), so that test shows the values are recovered."""

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

import ngmpc_jax as ng
from ngmpc_jax.logs import write_steps_csv

from .conftest import ROOT

PAPER, PHYSICS = str(ROOT / "configs" / "paper.toml"), str(ROOT / "configs" / "physics.toml")
MOVES = ((0.0, 60.0), (120.0, 50.0))    # (start, reference) mm: extend, retract
TRUTH_PHYSICS = {"conductance_dm3_s_bar": 0.025, "coulomb_N": 5.0, "static_N": 6.0}
TRUTH_ARX = {"ext": {"gain": 0.7, "deadzone": 12.0, "delay": 2}, "ret": {"gain": 0.9, "deadzone": 20.0, "delay": 1}}


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "ngmpc_cli", *args], capture_output=True, text=True, timeout=900)


def _log(path, ys, us):
    rng = np.random.default_rng(0)
    exps = {}
    for name, (start, ref), y, u in zip(("ext", "ret"), MOVES, ys, us):
        y = np.round((np.asarray(y) + 0.005 * rng.standard_normal(len(y))) / 0.01) * 0.01   # noise, then the encoder
        y[0] = start
        exps[name] = {"time_s": np.arange(len(y)) * 0.01, "r_mm": np.full(len(y), ref), "y_mm": y,
                      "u_pwm": np.asarray(u)}
    write_steps_csv(path, exps)
    return path


@pytest.fixture(scope="module")
def physics_rig_log(tmp_path_factory):
    from ngmpc_jax.experiment import simulate

    rig = ng.load_config(PHYSICS)
    rig = dataclasses.replace(rig, physics_plant=dataclasses.replace(rig.physics_plant, **TRUTH_PHYSICS))
    ys, us = [], []
    for start, ref in MOVES:
        run = ng.config.replace(rig, {"experiment.duration_s": 4.0, "tuning.duration_s": 4.0,
                                      "experiment.start_mm": start, "experiment.distances_mm": [ref - start]})
        row = simulate(run, controller="cmpc", trajectories=True)["results"][0]
        ys.append(row["y_mm"])
        us.append(row["u_pwm"])
    return _log(tmp_path_factory.mktemp("phys") / "steps.csv", ys, us)


@pytest.fixture(scope="module")
def arx_rig_log(tmp_path_factory):
    import jax.numpy as jnp

    from ngmpc_jax.closed_loop import rollout
    from ngmpc_jax.loop import LoopSpec
    from ngmpc_jax.model import plant_from_config
    from ngmpc_jax.perturbations import is_companion
    from tuning.calibrate import perturbation_of

    cfg = ng.config.replace(ng.load_config(PAPER), {"experiment.duration_s": 4.0, "tuning.duration_s": 4.0})
    t = list(TRUTH_ARX.values())
    pert, ps = perturbation_of({"gain": np.array([v["gain"] for v in t]),
                                "deadzone_extend": np.array([v["deadzone"] for v in t]),
                                "deadzone_retract": np.array([v["deadzone"] for v in t]),
                                "delay": np.array([float(v["delay"]) for v in t])}, 2, cfg.plant.stroke_mm)
    plant = plant_from_config(cfg.plant)
    ps = dataclasses.replace(ps, companion=is_companion(np.asarray(plant.Ap), np.asarray(plant.Bp)))
    spec = LoopSpec.from_config(cfg, "cmpc", dtype="float64", trajectories=True)
    res = rollout(spec, spec.controller.params(cfg), jnp.asarray([m[1] for m in MOVES]), plant, plant,
                  perturbation=pert, perturbation_static=ps, start_mm=np.array([m[0] for m in MOVES]))
    return _log(tmp_path_factory.mktemp("arx") / "steps.csv", np.asarray(res.ys), np.asarray(res.us))


def _compare_rms(config, log, tmp_path):
    r = _cli("compare", config, "--measured", str(log), "--controller", "cmpc", "--out", str(tmp_path / "cmp"))
    assert r.returncode == 0, r.stderr
    return {e["experiment"]: e for e in json.loads((tmp_path / "cmp" / "compare.json").read_text())["experiments"]}


def test_physics_plant_from_a_step_log_recovers_the_rig(physics_rig_log, tmp_path):
    out = tmp_path / "cal"
    r = _cli("calibrate", PHYSICS, "--measured", str(physics_rig_log), "--controller", "cmpc", "--n", "32",
             "--rounds", "3", "--out", str(out), "--no-progress")
    assert r.returncode == 0, r.stderr
    assert "RMS position error" in r.stdout and r.stderr == ""
    res = json.loads((out / "calibration.json").read_text())
    assert res["fitted"] == "physics_plant"
    before = {e["experiment"]: e["y_rms_before_mm"] for e in res["experiments"]}
    after = {e["experiment"]: e["y_rms_after_mm"] for e in res["experiments"]}
    assert all(after[k] < 0.5 * before[k] for k in before), (before, after)
    # the valve conductance, which sets the speed of the long moves, is recovered
    assert res["values"]["conductance_dm3_s_bar"] == pytest.approx(TRUTH_PHYSICS["conductance_dm3_s_bar"], rel=0.15)
    # compare (simulate's path) of the written config sees the error the calibration reports, and the config as
    # given the error it reports before
    cal = _compare_rms(str(out / "calibrated.toml"), physics_rig_log, tmp_path / "a")
    given = _compare_rms(PHYSICS, physics_rig_log, tmp_path / "b")
    for k in before:
        assert cal[k]["error"]["y_rms_mm"] == pytest.approx(after[k], rel=1e-6, abs=1e-9), k
        assert given[k]["error"]["y_rms_mm"] == pytest.approx(before[k], rel=1e-6, abs=1e-9), k
    assert (out / "calibration_ret.png").stat().st_size > 10_000
    assert "| ret | 120 | -70 |" in (out / "calibration.md").read_text()


def test_perturbation_ranges_from_a_step_log_recover_each_experiment(arx_rig_log, tmp_path):
    out = tmp_path / "cal"
    # a config whose own experiment starts away from 0 (the log's experiments are what is fitted)
    r = _cli("calibrate", PAPER, "--measured", str(arx_rig_log), "--controller", "cmpc", "--out", str(out),
             "--no-progress", "--set", "experiment.start_mm=150", "--set", "experiment.distances_mm=[-50.0]")
    assert r.returncode == 0, r.stderr
    res = json.loads((out / "calibration.json").read_text())
    assert res["fitted"] == "perturbations"
    for name, truth in TRUTH_ARX.items():
        got = res["values"][name]
        assert got["delay"] == truth["delay"], (name, got)
        assert got["gain"] == pytest.approx(truth["gain"], rel=0.03), (name, got)
        assert got["deadzone_extend"] == pytest.approx(truth["deadzone"], abs=3.0), (name, got)
    assert all(e["y_rms_after_mm"] < 0.05 < e["y_rms_before_mm"] for e in res["experiments"])
    # the proposed ranges cover both rigs and are what calibrated.toml holds
    cal = ng.load_config(out / "calibrated.toml")
    gain = cal.perturbations.get("gain")
    assert gain.dist == "uniform" and gain.low <= 0.7 * 1.03 and gain.high >= 0.9 * 0.97
    assert sorted(cal.perturbations.get("delay").values) == [1.0, 2.0]
    assert cal.perturbations.get("coulomb").value == 0.0   # carried by the dead-zone
    gain_line = next(ln for ln in (out / "calibrated.toml").read_text().splitlines() if ln.startswith("gain ="))
    assert gain_line.endswith("# fitted by ngmpc calibrate to steps.csv"), gain_line   # not the old value's comment
    assert (cal.mpc, cal.plant) == (ng.load_config(PAPER).mpc, ng.load_config(PAPER).plant)


def test_a_table_takes_no_controller_and_a_bad_log_gets_one_line(physics_rig_log, tmp_path):
    r = _cli("calibrate", PHYSICS, "--controller", "cmpc", "--out", str(tmp_path / "a"))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "--controller" in r.stderr, r.stderr
    r = _cli("calibrate", PHYSICS, "--gains", PAPER, "--measured", str(tmp_path / "none.csv"), "--out", str(tmp_path / "a"))
    assert r.returncode == 2 and "none.csv" in r.stderr and "table of step metrics" not in r.stderr, r.stderr
    bad = tmp_path / "bad.csv"
    lines = physics_rig_log.read_text().splitlines()
    lines[7] = lines[7].rsplit(",", 1)[0] + ",abc"
    bad.write_text("\n".join(lines) + "\n")
    r = _cli("calibrate", PHYSICS, "--measured", str(bad), "--out", str(tmp_path / "b"))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "u_pwm" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
