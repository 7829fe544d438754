"""The full-command arrival (ngmpc_jax.bounds): against a plain NumPy loop of the perturbed linear model,
against a bang-bang closed loop that holds the full command (equal, sample for sample), and below the
settling time of every controller, on the linear model and on the physics plant with exact stick/slip,
extending and retracting; refused where a cleverer command arrives sooner (linear end stops, friction)."""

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
# The linear model on which the full command is the fastest: no end stops, no stiction or Coulomb loss
LINEAR = ["perturbations.end_stops=false", "perturbations.stiction=0.0", "perturbations.coulomb=0.0"]


def _numpy_arrival(cfg, scen, i, d, steps):
    """Scenario ``i`` of the linear model under +u_max from rest, in the standard state-space form
    x(k+1) = Ap x + Bp u, y = Cp x, with the command path written out: quantised, delayed, the
    extend dead zone taken off, times the gain and the extend gain."""
    v = {k: float(x[i]) for k, x in scen.values.items()}
    Ap = np.asarray(scen.Ap[i] if scen.Ap is not None else cfg.plant.Ap, float)
    Bp = np.reshape(scen.Bp[i] if scen.Bp is not None else cfg.plant.Bp, (-1,))
    Cp = np.reshape(scen.Cp[i] if scen.Cp is not None else cfg.plant.Cp, (-1,))
    u_max = round(cfg.mpc.u_max)
    drive = max(u_max - v["deadzone_extend"], 0.0) * v["gain"] * v["gain_extend"]
    x = np.zeros(len(Ap))
    for k in range(steps):
        if Cp @ x >= (1.0 - cfg.experiment.settling_band) * d:
            return k
        u = drive if k >= int(v["delay"]) else 0.0
        x = Ap @ x + Bp * u
    return steps


def test_linear_arrival_equals_a_plain_numpy_loop():
    cfg = ng.load_config(PAPER, ["experiment.duration_s=3.0", *LINEAR])
    scen = draw_scenarios(cfg, 48, 5)
    t = full_command_arrival(cfg, scen)
    assert t.shape == (48, 3)
    for i in range(48):
        for j, d in enumerate(cfg.experiment.distances_mm):
            k = _numpy_arrival(cfg, scen, i, d, cfg.steps)
            assert t[i, j] == (math.inf if k == cfg.steps else k * cfg.plant.Ts), (i, d)
    assert np.isfinite(t).all() and (np.diff(t, axis=1) > 0).all()  # farther takes longer, every rig


def _first_at_band(ys, start, refs, band):
    """First sample of each stored trajectory (n, D, T) at or past the band's near edge, the move from
    ``start`` to each of ``refs`` in its own direction."""
    refs = np.asarray(refs, float)[None, :, None]
    sgn = np.sign(refs - start)
    hit = sgn * (ys - refs) >= -band * np.abs(refs - start)
    return np.where(hit.any(-1), hit.argmax(-1), ys.shape[-1])


def _closed_loop(cfg, name, params, scen):
    from tuning.montecarlo import _run_chunk

    ctrl = ng.controllers.get(name)
    loop = LoopSpec.from_config(cfg, ctrl, dtype="float64", smooth=False).replace(trajectories=True)
    res = _run_chunk(cfg, loop, params, scen, 0, perturbation_static(cfg, scen))
    D = len(cfg.experiment.distances_mm)
    return (np.asarray(res.ys).reshape(scen.n, D, -1),
            np.asarray(res.metrics.settling_time_s, float).reshape(scen.n, D))


@pytest.mark.parametrize("config,n,overrides,start", [
    (PAPER, 32, ["experiment.duration_s=4.0", *LINEAR], 0.0),
    pytest.param(PAPER, 16, ["experiment.duration_s=3.0", *LINEAR, "experiment.start_mm=160.0",
                             "experiment.distances_mm=[-50.0, -100.0]"], 160.0, marks=pytest.mark.slow),
    (PHYSICS, 12, ["experiment.duration_s=4.0", 'physics_plant.friction="exact"'], 0.0),
    pytest.param(PHYSICS, 6, ["experiment.duration_s=3.0", 'physics_plant.friction="exact"',
                              "physics_plant.initial_position_mm=30.0", "experiment.distances_mm=[5.0, 90.0]"], 30.0,
                 marks=pytest.mark.slow),
], ids=["linear", "linear-retract", "physics-exact", "physics-from-30-mm-both-ways"])
def test_no_controller_beats_the_bound_and_bang_bang_meets_it(config, n, overrides, start):
    cfg = ng.load_config(config, overrides)
    scen = draw_scenarios(cfg, n, 3)
    t = full_command_arrival(cfg, scen)
    assert np.isfinite(t).all()
    k_bound = np.round(t / cfg.plant.Ts)
    refs = np.asarray(cfg.experiment.start_mm) + np.asarray(cfg.experiment.distances_mm)   # absolute references
    band = cfg.experiment.settling_band
    # Bang-bang: PI with kp = 10^5 counts/mm holds the full command until the rod is within 0.003 mm of
    # the target, so it reaches the band's edge exactly when the full command does, sample for sample:
    # the bound runs the closed loop's own plant path (delay, quantiser, friction, perturbations).
    pi = ng.controllers.get("pi").params(cfg)._replace(kp=np.float64(1e5), ki=np.float64(0.0))
    ys, _ = _closed_loop(cfg, "pi", pi, scen)
    np.testing.assert_array_equal(_first_at_band(ys, start, refs, band), k_bound)
    # Every controller, as configured: the rod gets to the band no sooner and settles no sooner.
    for name in ("ng-cmpc", "cmpc", "pi", "pfc-o"):
        ys, ts = _closed_loop(cfg, name, ng.controllers.get(name).params(cfg), scen)
        assert (_first_at_band(ys, start, refs, band) >= k_bound).all(), name
        settled = np.isfinite(ts)
        assert settled.any() or name in ("pi", "pfc-o"), name   # the baselines' fitted gains may not settle in 3 s
        assert (ts[settled] >= t[settled] - 1e-12).all(), name


def test_linear_end_stops_and_friction_are_refused_as_a_cleverer_command_arrives_sooner():
    """On the linear model an end stop zeroes the motion but keeps the last drive: u_min into the stop
    at 0 mm for a few samples, then u_max, arrives before the full command does. So it is refused."""
    import jax.numpy as jnp

    from ngmpc_jax import plants
    from ngmpc_jax.model import plant_from_config
    from ngmpc_jax.scenarios import perturbation_arrays, simulated_plant

    cfg = ng.load_config(PAPER, ["experiment.duration_s=3.0", "perturbations.stiction=0.0", "perturbations.coulomb=0.0"])
    scen = draw_scenarios(cfg, 2, 5)
    ps = perturbation_static(cfg, scen)
    plant, _ = plants.canonical(simulated_plant(cfg, scen, 1), plant_from_config(cfg.plant), 2)
    i, r = 0, 100.0
    pl = plants.prepare(ng_tree_index(plant, i) if plants.batch_axis(plant) == 0 else plant)
    q = ng_tree_index(perturbation_arrays(scen, 0), i)

    def arrival(K):
        s = plants.init(pl, ps, 0.0)
        for k in range(cfg.steps):
            if float(plants.output(pl, s)) >= (1 - cfg.experiment.settling_band) * r:
                return k
            s = plants.step(pl, q, ps, s, jnp.float64(cfg.mpc.u_min if k < K else cfg.mpc.u_max))
        return cfg.steps

    assert min(arrival(K) for K in (2, 3, 4)) < arrival(0)   # the counterexample
    with pytest.raises(ng.ConfigError, match="end_stops"):
        full_command_arrival(cfg, scen)
    for extra in (["perturbations.stiction=5.0"], ["perturbations.coulomb=2.0"]):
        c = ng.load_config(PAPER, ["perturbations.end_stops=false", "perturbations.stiction=0.0",
                                   "perturbations.coulomb=0.0", *extra])
        with pytest.raises(ng.ConfigError, match="stiction|coulomb"):
            full_command_arrival(c, n=2)
    ringing = ng.load_config(PAPER, [*LINEAR, "plant.Ap=[[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.81, -1.44, 1.5]]"])  # poles 0.9, 0.3 +- 0.9j
    with pytest.raises(ng.ConfigError, match="impulse response"):
        full_command_arrival(ringing, n=2)


def ng_tree_index(tree, i):
    import jax

    return jax.tree.map(lambda x: x[i], tree)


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


def test_script_writes_the_bound_and_its_table(tmp_path):
    import json

    out = tmp_path / "bound"
    p = _script(str(PAPER), "--n", "16", "--seed", "5", "--target", "0.8", "--set", "experiment.duration_s=3.0",
            *(a for x in LINEAR for a in ("--set", x)), "--out", str(out))
    assert p.returncode == 0, p.stderr
    s = json.loads((out / "bound.json").read_text())
    cfg = ng.load_config(PAPER, ["experiment.duration_s=3.0", *LINEAR])
    t = full_command_arrival(cfg, n=16, seed=5)   # the Monte Carlo's draws for that seed
    assert s["pooled"]["share_over_target"] == pytest.approx(np.mean(t > 0.8))
    assert s["per_distance"]["150"]["p95"] == pytest.approx(np.percentile(t[:, 2], 95))
    csv = (out / "arrival.csv").read_text().splitlines()
    assert csv[0] == "scenario,arrival_s@50,arrival_s@100,arrival_s@150" and len(csv) == 17
    assert ("no controller" in p.stdout) == (np.percentile(t, 95) > 0.8)


def _script(*a):
    import subprocess
    import sys

    return subprocess.run([sys.executable, "scripts/settling_bound.py", *a], cwd=ROOT, capture_output=True, text=True,
                          timeout=600)


@pytest.mark.slow
def test_script_refuses_bad_input_in_one_line_and_touches_no_user_file(tmp_path):
    run = _script
    for bad, field in ((["--n", "0"], "--n"), (["--set", "mpc.Np=-1"], "mpc.Np"), (["--target", "nan"], "--target"),
                       (["--n", "abc"], "--n"), (["--bogus"], "--bogus"), ([], "end_stops")):
        q = run(str(PAPER), *bad, "--out", str(tmp_path / "never"))
        assert q.returncode == 2 and field in q.stderr and "Traceback" not in q.stderr, q.stderr
        assert len(q.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "never").exists()
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("mine")
    q = run(str(PAPER), "--n", "2", *(a for x in LINEAR for a in ("--set", x)), "--out", str(tmp_path / "mine"))
    assert q.returncode == 2 and (tmp_path / "mine" / "notes.txt").read_text() == "mine"
    # another command's output (its marker names that command) is not this script's to replace
    other = tmp_path / "other"
    other.mkdir()
    (other / ".ngmpc-output.json").write_text('{"command": "tune"}')
    (other / "tuned.toml").write_text("x")
    q = run(str(PAPER), "--n", "2", *(a for x in LINEAR for a in ("--set", x)), "--out", str(other))
    assert q.returncode == 2 and (other / "tuned.toml").read_text() == "x", q.stderr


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
