"""ngmpc compare: measured step logs against the simulation. The 'measured' log is the physics
plant's closed loop (configs/physics.toml, NG-CMPC with Table 1's gains), written in the step-log
format; compared with the physics config itself the NumPy metrics of the log must equal the JAX
rollout's streaming metrics and the error must vanish, and compared with the ARX model
(configs/paper.toml) the simulated side must equal a direct `ngmpc simulate` of the same steps."""

import json
import subprocess
import sys

import numpy as np
import pytest

from ngmpc_jax.logs import write_steps_csv

from .conftest import ROOT

PAPER, PHYSICS = str(ROOT / "configs" / "paper.toml"), str(ROOT / "configs" / "physics.toml")
DUR = "experiment.duration_s=5.0"
METRICS = ("rise_time_s", "settling_time_s", "overshoot_pct", "steady_state_error_mm", "max_abs_u_pwm")


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "ngmpc_cli", *args], capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def physics_log(tmp_path_factory):
    r = _cli("simulate", PHYSICS, "--set", DUR, "--distance", "50", "--distance", "120", "--json", "--trajectory")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    exps = {}
    for row in out["results"]:
        y = np.asarray(row["y_mm"])
        t = np.arange(y.size) * 0.01
        exps[f"step_{row['distance_mm']:g}mm"] = {"time_s": t, "r_mm": np.full(y.size, row["distance_mm"]),
                                                 "y_mm": y, "u_pwm": np.asarray(row["u_pwm"])}
    path = tmp_path_factory.mktemp("log") / "steps.csv"
    write_steps_csv(path, exps)
    return path, out


def test_compare_with_its_own_plant_has_no_error_and_numpy_metrics_equal_the_rollout(physics_log, tmp_path):
    path, sim = physics_log
    r = _cli("compare", PHYSICS, "--set", DUR, "--measured", str(path), "--out", str(tmp_path / "c"))
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "c" / "compare.json").read_text())
    assert [e["experiment"] for e in res["experiments"]] == ["step_50mm", "step_120mm"]
    for e, row in zip(res["experiments"], sim["results"]):
        assert e["error"]["y_max_abs_mm"] == 0.0 and e["error"]["u_rms_pwm"] == 0.0
        for k in METRICS:
            assert e["measured"][k] == pytest.approx(row[k], abs=1e-9), k
    assert (tmp_path / "c" / "compare_step_50mm.png").stat().st_size > 10_000
    assert "step_120mm,120.0,overshoot_pct," in (tmp_path / "c" / "compare.csv").read_text()


def test_compare_against_the_model_simulates_what_simulate_does(physics_log, tmp_path):
    path, _ = physics_log
    r = _cli("compare", PAPER, "--set", DUR, "--measured", str(path), "--out", str(tmp_path / "c"))
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "c" / "compare.json").read_text())
    direct = _cli("simulate", PAPER, "--set", DUR, "--distance", "50", "--distance", "120", "--json")
    assert direct.returncode == 0, direct.stderr
    for e, row in zip(res["experiments"], json.loads(direct.stdout)["results"]):
        for k in METRICS:
            assert e["simulated"][k] == row[k], k
        assert e["error"]["y_rms_mm"] > 0.01   # the physics plant is not the ARX model


@pytest.mark.parametrize("edit, needle", [
    (lambda t, r, y: (t * 2.0, r, y), "plant.Ts"),
    (lambda t, r, y: (t, np.where(np.arange(r.size) > 5, r + 1.0, r), y), "r_mm changes at sample 6"),
    (lambda t, r, y: (t, r, y - 3.0), "starts at y = -3 mm, outside the stroke"),
    (lambda t, r, y: (t, np.full(r.size, 0.2), y), "within 0.5 mm of the start"),
    (lambda t, r, y: (t[:60], r[:60], y[:60]), "at least 1 s"),
])
def test_logs_compare_cannot_use_get_one_line(tmp_path, edit, needle):
    n = 150
    t = np.arange(n) * 0.01
    t, r, y = edit(t, np.full(n, 40.0), np.linspace(0, 40, n))
    path = tmp_path / "bad.csv"
    write_steps_csv(path, {"e1": {"time_s": t, "r_mm": r, "y_mm": y, "u_pwm": np.zeros(t.size)}})
    res = _cli("compare", PAPER, "--measured", str(path), "--out", str(tmp_path / "c"))
    assert res.returncode == 2
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0], res.stderr
    assert not (tmp_path / "c").exists()


@pytest.mark.slow  # 23 s (three CLI runs on the physics plant); moves from a start stay in the default suite (test_rollout)
def test_retract_moves_from_anywhere_in_the_stroke(tmp_path):
    """A log of retract and extend moves from 150 mm and 60 mm, made by the physics plant started
    at rest there (ngmpc simulate with experiment.start_mm): compare starts its simulation where
    each experiment's rod was first measured, so against its own plant the error vanishes, and
    the measured metrics (NumPy, of the move in its own direction) equal the rollout's."""
    exps, sims = {}, {}
    for start, dist in ((150.0, -90.0), (60.0, 70.0)):
        r = _cli("simulate", PHYSICS, "--set", DUR, "--set", f"experiment.start_mm={start}", "--distance", str(dist),
                 "--json", "--trajectory")
        assert r.returncode == 0, r.stderr
        row = json.loads(r.stdout)["results"][0]
        y = np.asarray(row["y_mm"])
        assert abs(y[0] - start) < 1e-9 and row["reference_mm"] == start + dist
        name = f"from_{start:g}_by_{dist:g}"
        exps[name] = {"time_s": np.arange(y.size) * 0.01, "r_mm": np.full(y.size, start + dist), "y_mm": y,
                      "u_pwm": np.asarray(row["u_pwm"])}
        sims[name] = row
    path = tmp_path / "moves.csv"
    write_steps_csv(path, exps)
    r = _cli("compare", PHYSICS, "--set", DUR, "--measured", str(path), "--out", str(tmp_path / "c"))
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "c" / "compare.json").read_text())
    for e in res["experiments"]:
        row = sims[e["experiment"]]
        assert e["error"]["y_max_abs_mm"] == 0.0 and e["error"]["u_rms_pwm"] == 0.0
        assert e["distance_mm"] == pytest.approx(row["distance_mm"], abs=1e-9)
        for k in METRICS:
            assert e["measured"][k] == pytest.approx(row[k], abs=1e-9), k
        assert row["overshoot_pct"] < 50.0 and row["rise_time_s"] is not None


@pytest.mark.slow  # 20-32 s: in the slow pass, to keep the default suite under 15 minutes
def test_simulate_and_montecarlo_run_an_exported_gain_file_and_say_so(tmp_path):
    """--gains gains.json (the verified file) runs the same controller as the config it was
    exported from: simulate's metrics equal the config's own; metrics.json and summary.json
    record the file, its kind and its checksum."""
    exp = tmp_path / "exp"
    r = _cli("export", PAPER, "--out", str(exp))
    assert r.returncode == 0, r.stderr
    sha = json.loads((exp / "gains.json").read_text())["sha256"]
    own = _cli("simulate", PAPER, "--set", DUR, "--json")
    via = _cli("simulate", PAPER, "--set", DUR, "--gains", str(exp / "gains.json"), "--json", "--out", str(tmp_path / "s"))
    assert own.returncode == 0 and via.returncode == 0, via.stderr
    for a, b in zip(json.loads(own.stdout)["results"], json.loads(via.stdout)["results"]):
        for k in METRICS:
            assert a[k] == b[k], k
    rec = json.loads((tmp_path / "s" / "metrics.json").read_text())["gains"]
    assert rec == {"file": str(exp / "gains.json"), "kind": "gain file", "sha256": sha}
    mc = _cli("montecarlo", PAPER, "--set", DUR, "--n", "8", "--gains", str(exp / "gains.json"), "--out",
              str(tmp_path / "m"), "--no-progress")
    assert mc.returncode == 0, mc.stderr
    assert json.loads((tmp_path / "m" / "summary.json").read_text())["gains"]["sha256"] == sha
