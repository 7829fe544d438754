"""The full-command arrival (ngmpc_jax.bounds): against a plain NumPy loop of the perturbed linear model,
against a bang-bang closed loop that holds the full command (equal, sample for sample), and below the
settling time of every controller, on the linear model and on the physics plant with exact stick/slip."""

import math
from pathlib import Path

import numpy as np
import pytest

import ngmpc_jax as ng
from ngmpc_jax.bounds import arrival_summary, full_command_arrival
from ngmpc_jax.loop import LoopSpec
from ngmpc_jax.scenarios import draw_scenarios, perturbation_static

ROOT = Path(__file__).resolve().parents[1]
PAPER, PHYSICS = ROOT / "configs" / "paper.toml", ROOT / "configs" / "physics.toml"


def _numpy_arrival(cfg, scen, i, d, steps):
    """Scenario ``i`` of the linear model under +u_max from rest, in the standard state-space form
    x(k+1) = Ap x + Bp u, y = Cp x, with the command path written out: quantised, delayed, the
    extend dead zone taken off, times the gain and the extend gain, less the Coulomb loss."""
    v = {k: float(x[i]) for k, x in scen.values.items()}
    Ap = np.asarray(scen.Ap[i] if scen.Ap is not None else cfg.plant.Ap, float)
    Bp = np.reshape(scen.Bp[i] if scen.Bp is not None else cfg.plant.Bp, (-1,))
    Cp = np.reshape(scen.Cp[i] if scen.Cp is not None else cfg.plant.Cp, (-1,))
    u_max = round(cfg.mpc.u_max)
    drive = max(u_max - v["deadzone_extend"], 0.0) * v["gain"] * v["gain_extend"]
    drive = max(drive - v["coulomb"], 0.0)
    assert abs(drive) >= v["stiction"]            # the full command never sticks
    x = np.zeros(len(Ap))
    for k in range(steps):
        if Cp @ x >= (1.0 - cfg.experiment.settling_band) * d:
            return k
        u = drive if k >= int(v["delay"]) else 0.0
        x = Ap @ x + Bp * u
    return steps


def test_linear_arrival_equals_a_plain_numpy_loop():
    cfg = ng.load_config(PAPER, ["experiment.duration_s=3.0"])
    scen = draw_scenarios(cfg, 48, 5)
    t = full_command_arrival(cfg, scen)
    assert t.shape == (48, 3)
    for i in range(48):
        for j, d in enumerate(cfg.experiment.distances_mm):
            k = _numpy_arrival(cfg, scen, i, d, cfg.steps)
            assert t[i, j] == (math.inf if k == cfg.steps else k * cfg.plant.Ts), (i, d)
    assert np.isfinite(t).all() and (np.diff(t, axis=1) > 0).all()  # farther takes longer, every rig


def _first_at_band(ys, dist, band):
    """First sample of each stored trajectory at or past the band's near edge (trajectories (n, D, T))."""
    hit = ys >= (1.0 - band) * np.asarray(dist)[None, :, None]
    return np.where(hit.any(-1), hit.argmax(-1), ys.shape[-1])


def _closed_loop(cfg, name, params, scen):
    from tuning.montecarlo import _run_chunk

    ctrl = ng.controllers.get(name)
    loop = LoopSpec.from_config(cfg, ctrl, dtype="float64", smooth=False).replace(trajectories=True)
    res = _run_chunk(cfg, loop, params, scen, 0, perturbation_static(cfg, scen))
    D = len(cfg.experiment.distances_mm)
    return (np.asarray(res.ys).reshape(scen.n, D, -1),
            np.asarray(res.metrics.settling_time_s, float).reshape(scen.n, D))


@pytest.mark.parametrize("config,n,overrides", [
    (PAPER, 32, ["experiment.duration_s=4.0"]),
    (PHYSICS, 12, ["experiment.duration_s=4.0", 'physics_plant.friction="exact"']),
], ids=["linear", "physics-exact"])
def test_no_controller_beats_the_bound_and_bang_bang_meets_it(config, n, overrides):
    cfg = ng.load_config(config, overrides)
    scen = draw_scenarios(cfg, n, 3)
    t = full_command_arrival(cfg, scen)
    k_bound = np.round(t / cfg.plant.Ts)
    dist, band = cfg.experiment.distances_mm, cfg.experiment.settling_band
    # Bang-bang: PI with kp = 10^5 counts/mm holds +u_max until the rod is within 0.003 mm of the
    # target, so it reaches the band's edge exactly when the full command does, sample for sample:
    # the bound runs the closed loop's own plant path (delay, quantiser, friction, perturbations).
    pi = ng.controllers.get("pi").params(cfg)._replace(kp=np.float64(1e5), ki=np.float64(0.0))
    ys, _ = _closed_loop(cfg, "pi", pi, scen)
    np.testing.assert_array_equal(_first_at_band(ys, dist, band), k_bound)
    # Every controller, as configured: the rod gets to the band no sooner and settles no sooner.
    for name in ("ng-cmpc", "cmpc", "pi", "pfc-o"):
        ys, ts = _closed_loop(cfg, name, ng.controllers.get(name).params(cfg), scen)
        assert (_first_at_band(ys, dist, band) >= k_bound).all(), name
        settled = np.isfinite(ts)
        assert settled.any(), name
        assert (ts[settled] >= t[settled] - 1e-12).all(), name


def test_summary_pools_like_the_montecarlo_and_keeps_never_as_none():
    t = np.array([[0.3, 0.8, 1.4], [0.4, 0.9, math.inf], [0.35, 0.85, 1.6]])
    s = arrival_summary(t, [50.0, 100.0, 150.0], 1.5)
    assert s["per_distance"]["50"]["p50"] == pytest.approx(0.35)
    assert s["per_distance"]["150"]["max"] is None and s["pooled"]["max"] is None
    assert s["per_distance"]["150"]["share_over_target"] == pytest.approx(2 / 3)   # inf counts as over
    assert s["pooled"]["share_over_target"] == pytest.approx(2 / 9)
    assert s["pooled"]["p50"] == pytest.approx(np.median(t))


def test_profile_is_refused():
    cfg = ng.load_config(PAPER, ["experiment.profile=[[0.0, 50.0], [2.0, 100.0]]"])
    with pytest.raises(ng.ConfigError, match="experiment.profile"):
        full_command_arrival(cfg, n=2)


def test_script_writes_the_bound_and_refuses_bad_input(tmp_path):
    import json
    import subprocess
    import sys

    out = tmp_path / "bound"
    run = lambda *a: subprocess.run([sys.executable, "scripts/settling_bound.py", *a], cwd=ROOT,  # noqa: E731
                                    capture_output=True, text=True, timeout=600)
    p = run(str(PAPER), "--n", "16", "--seed", "5", "--target", "0.8", "--set", "experiment.duration_s=3.0",
            "--out", str(out))
    assert p.returncode == 0, p.stderr
    s = json.loads((out / "bound.json").read_text())
    cfg = ng.load_config(PAPER, ["experiment.duration_s=3.0"])
    t = full_command_arrival(cfg, n=16, seed=5)   # the Monte Carlo's draws for that seed
    assert s["pooled"]["share_over_target"] == pytest.approx(np.mean(t > 0.8))
    assert s["per_distance"]["150"]["p95"] == pytest.approx(np.percentile(t[:, 2], 95))
    csv = (out / "arrival.csv").read_text().splitlines()
    assert csv[0] == "scenario,arrival_s@50,arrival_s@100,arrival_s@150" and len(csv) == 17
    assert ("no controller" in p.stdout) == (np.mean(t > 0.8) > 0.05)
    for bad, field in ((["--n", "0"], "--n"), (["--set", "mpc.Np=-1"], "mpc.Np"), (["--target", "nan"], "--target")):
        q = run(str(PAPER), *bad, "--out", str(tmp_path / "never"))
        assert q.returncode == 2 and field in q.stderr and "Traceback" not in q.stderr, q.stderr
        assert len(q.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "never").exists()
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("mine")
    q = run(str(PAPER), "--n", "2", "--out", str(tmp_path / "mine"))
    assert q.returncode == 2 and (tmp_path / "mine" / "notes.txt").read_text() == "mine"


@pytest.mark.slow
def test_script_sigterm_leaves_nothing(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    p = subprocess.Popen([sys.executable, "scripts/settling_bound.py", str(PHYSICS), "--n", "200000", "--out",
                          str(tmp_path / "bound")], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not list(tmp_path.glob(".bound.tmp-*")) and time.monotonic() < deadline and p.poll() is None:
        time.sleep(0.05)
    assert list(tmp_path.glob(".bound.tmp-*")), "the script never started writing"
    time.sleep(1.0)   # inside the computation
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 143, err
    assert err.strip().splitlines() == ["settling_bound: interrupted (SIGTERM)"]
    assert list(tmp_path.iterdir()) == []
