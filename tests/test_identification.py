"""Identification (ARX(3) least squares, NRMSE fit), the physics plant in closed loop, the
hunting metric and the physics plant's config checks."""

import json
import tomllib

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

from ngmpc_jax import physics as ph
from ngmpc_cli.main import main
from ngmpc_jax.config import ConfigError, load_config
from ngmpc_jax.identification import arx_companion, fit_arx, nrmse_fit, simulate_arx

from .conftest import PAPER, ROOT

PHYSICS = ROOT / "configs" / "physics.toml"


def _state_space_output(Ap, Bp, Cp, u):
    x = np.zeros(len(Bp))
    out = []
    for uk in u:
        out.append(float(np.dot(Cp, x)))
        x = Ap @ x + Bp * uk
    return np.asarray(out)


def test_least_squares_recovers_eq1_and_its_companion_form():
    Ap = np.array([[0, 1, 0], [0, 0, 1], [0.1284, -0.9976, 1.8690]])
    Bp = np.array([0.0, 0.0, 1.0])
    Cp = np.array([0.0016, 0.0, 0.0])
    rng = np.random.default_rng(3)
    u = np.repeat(rng.uniform(-255, 255, 80), 25)
    y = _state_space_output(Ap, Bp, Cp, u)  # eq. (1) stepped directly, not through the ARX code
    a, b = fit_arx(u, y, 3, 1, 3)
    np.testing.assert_allclose(a, [-1.8690, 0.9976, -0.1284], rtol=1e-8)
    np.testing.assert_allclose(b, [0.0016], rtol=1e-8)
    A2, B2, C2 = arx_companion(a, b, 3)
    np.testing.assert_allclose(A2, Ap, atol=1e-9)
    np.testing.assert_allclose(B2, Bp)
    np.testing.assert_allclose(C2, Cp, atol=1e-12)
    np.testing.assert_allclose(simulate_arx(a, b, 3, u), y, atol=1e-6)
    # a general numerator (nb = 3, nk = 1): the companion form reproduces the ARX simulation
    a3, b3 = np.array([-1.5, 0.7, -0.1]), np.array([0.002, 0.001, -0.0005])
    A3, B3, C3 = arx_companion(a3, b3, 1)
    np.testing.assert_allclose(_state_space_output(A3, B3, C3, u), simulate_arx(a3, b3, 1, u), atol=1e-8)


def test_estimated_initial_state_is_compares_default():
    from ngmpc_jax.identification import estimated_initial_response

    Ap = np.array([[0, 1, 0], [0, 0, 1], [0.1284, -0.9976, 1.8690]])
    Bp, Cp = np.array([0.0, 0.0, 1.0]), np.array([0.0016, 0.0, 0.0])
    u = np.repeat(np.random.default_rng(5).uniform(-200, 200, 40), 20)
    x0 = np.array([3000.0, 3010.0, 3020.0])  # the rod starts at 4.8 mm, moving
    x, y = x0.copy(), []
    for uk in u:
        y.append(Cp @ x)
        x = Ap @ x + Bp * uk
    y = np.asarray(y)
    y_zero = _state_space_output(Ap, Bp, Cp, u)
    assert nrmse_fit(y, y_zero) < 90.0                       # from rest, the start is missed...
    assert nrmse_fit(y, estimated_initial_response(Ap, Cp, y, y_zero)) == pytest.approx(100.0, abs=1e-6)  # ...not here


def test_nrmse_fit_is_matlabs_formula():
    y = np.array([0.0, 1.0, 3.0, 2.0, 5.0])
    ys = np.array([0.5, 1.0, 2.0, 2.5, 4.0])
    direct = 100 * (1 - np.sqrt(0.25 + 0 + 1 + 0.25 + 1) / np.sqrt(np.sum((y - 2.2) ** 2)))
    assert nrmse_fit(y, ys) == pytest.approx(direct, rel=1e-12)
    assert nrmse_fit(y, y) == 100.0
    assert nrmse_fit(y, np.full(5, 2.2)) == pytest.approx(0.0, abs=1e-12)


def test_identify_command_writes_a_usable_model(capsys, tmp_path):
    out = tmp_path / "ident"
    rc = main(["identify", str(PHYSICS), "--out", str(out), "--samples", "600"])
    assert rc == 0, capsys.readouterr().err
    summary = json.loads((out / "identification.json").read_text())
    assert set(summary) >= {"fit_pct", "poles", "dominant_pole", "Ap", "Bp", "Cp", "a", "b"}
    data = np.genfromtxt(out / "identification.csv", delimiter=",", names=True)
    assert data.size == 600 and (out / "identification.png").stat().st_size > 1000
    # the reported fit is the NRMSE of the CSV's columns, and the written model is the one fitted
    assert summary["fit_pct"] == pytest.approx(nrmse_fit(data["y_mm"], data["y_sim_mm"]), rel=1e-9)
    assert summary["fit_pct"] >= summary["fit_pct_zero_initial_state"]
    a, b = fit_arx(data["u_pwm"], data["y_mm"], 3, 1, 3)
    np.testing.assert_allclose(summary["a"], a, rtol=1e-9)
    cfg = load_config(out / "identified.toml")
    assert cfg.plant.kind == "physics"
    np.testing.assert_allclose(np.asarray(cfg.plant.Ap), summary["Ap"])
    assert 0.0 < data["y_mm"].min() + 1e-9 and data["y_mm"].max() < 200.0  # the rod stayed inside the stroke
    capsys.readouterr()
    rc = main(["identify", str(PHYSICS), "--out", str(tmp_path / "bad"), "--nk", "3", "--nb", "2"])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "--nb" in err and not (tmp_path / "bad").exists()


def test_physics_closed_loop_matches_realtime_controller_loop(paper_design):
    """The JAX rollout with the physics plant against the NumPy + piqp controller stepping the
    same plant sample by sample."""
    from ngmpc_jax import controllers
    from ngmpc_jax.closed_loop import rollout
    from ngmpc_jax.design import make_design, static_from_config
    from ngmpc_jax.loop import LoopSpec
    from ngmpc_jax.model import plant_from_config
    from ngmpc_jax.realtime import RealtimeController
    from ngmpc_jax.scenarios import simulated_plant

    cfg = load_config(PHYSICS)
    pp = simulated_plant(cfg)
    design_plant = plant_from_config(cfg.plant)
    params, static = controllers.get("cmpc").params(cfg), static_from_config(cfg)
    steps = 150
    res = rollout(LoopSpec("cmpc", static, steps, 0.01, trajectories=True), params, jnp.asarray([60.0]), pp,
                  design_plant)
    ctl = RealtimeController.from_design(make_design(design_plant, params, static), params, static)
    step = jax.jit(ph.physics_step)
    s = ph.physics_init(pp)
    ys, us = [], []
    for _ in range(steps):
        y = float(ph.physics_output(s))
        u = ctl.step(y, 60.0)
        ys.append(y)
        us.append(u)
        s = step(pp, s, jnp.asarray(u))
    np.testing.assert_allclose(np.asarray(res.ys[0]), ys, atol=1e-6)
    np.testing.assert_allclose(np.asarray(res.us[0]), us, atol=1e-5)
    assert max(ys) > 50.0
    # the streamed peak-to-peak over the last second is the trajectory's, by NumPy
    assert float(res.metrics.peak_to_peak_mm[0]) == pytest.approx(np.ptp(ys[-100:]), abs=1e-9)


def test_montecarlo_flags_hunting_on_the_physics_plant():
    from ngmpc_jax.design import params_from_config
    from tuning.montecarlo import run_montecarlo

    cfg = load_config(PHYSICS, ["experiment.duration_s=6.0", "experiment.distances_mm=[80.0]",
                                "montecarlo.envelope_scenarios=0"])
    res = run_montecarlo(cfg, params_from_config(cfg), 16, 0, progress=False)
    pp = res.metrics["peak_to_peak_mm"][:, 0]
    np.testing.assert_array_equal(res.reasons["hunting"], pp > cfg.montecarlo.hunting_limit_mm)
    assert res.reasons["hunting"].any()  # Table 1's gains hunt on the stick-slip rig
    assert not res.reasons["unstable"].any()  # the linear check does not apply to the physics plant
    # scenario values: the physics families vary, the linear ones stay nominal
    assert np.ptp(res.scenarios.values["payload_kg"]) > 0 and np.all(res.scenarios.values["gain"] == 1.0)


def test_physics_config_errors_name_the_field():
    with pytest.raises(ConfigError, match=r"^perturbations.payload_kg acts on the physics plant only"):
        load_config(PAPER, ["perturbations.payload_kg=2.0"])
    with pytest.raises(ConfigError, match=r"^perturbations.stiction acts on the arx plant only"):
        load_config(PHYSICS, ["perturbations.stiction=2.0"])
    with pytest.raises(ConfigError, match=r"^physics_plant.rod_mm must be < physics_plant.bore_mm"):
        load_config(PHYSICS, ["physics_plant.rod_mm=50.0"])
    with pytest.raises(ConfigError, match=r"^physics_plant.kappa must be in \(1, 1.4\]"):
        load_config(PHYSICS, ["physics_plant.kappa=1.5"])
    with pytest.raises(ConfigError, match=r"^plant.kind must be 'arx' or 'physics'"):
        load_config(PAPER, ["plant.kind=linear"])
    with pytest.raises(ConfigError, match=r"^montecarlo.hunting_limit_mm must be > 0 mm"):
        load_config(PHYSICS, ["montecarlo.hunting_limit_mm=0"])


@pytest.mark.slow  # 20-32 s: in the slow pass, to keep the default suite under 15 minutes
def test_tuner_batch_runs_the_lugre_physics_plant():
    """With tuning.batch_friction = "lugre" (physics.toml tunes on exact friction, by population search), the tuner's
    batch holds the physics plant with LuGre friction (smooth, and it can stick), and its loss has a finite gradient
    that agrees with central differences along a random direction."""
    from tuning.problem import make_problem

    cfg = load_config(PHYSICS, ["tuning.n_plants=1", "experiment.distances_mm=[60.0]", 'tuning.batch_friction="lugre"'])
    prob = make_problem(cfg, steps=120, smooth=True)   # a gradient: the options' smooth forms
    plant = prob.batch.plant
    assert isinstance(plant, ph.PhysicsPlant) and plant.friction == "lugre" and plant.mass.shape == (2,)
    assert float(plant.mass[1]) != float(plant.mass[0])  # scenario 1 carries its payload
    flat, unravel = jax.flatten_util.ravel_pytree(prob.theta0())
    data = prob.batch.data()
    f = jax.jit(lambda v: prob.loss(unravel(v), data)[0])
    val, g = jax.value_and_grad(f)(flat)
    assert np.isfinite(float(val)) and np.all(np.isfinite(np.asarray(g))) and np.any(np.asarray(g) != 0)
    d = jnp.asarray(np.random.default_rng(0).standard_normal(flat.shape))
    h = 1e-5
    fd = (float(f(flat + h * d)) - float(f(flat - h * d))) / (2 * h)
    assert float(jnp.dot(g, d)) == pytest.approx(fd, rel=2e-2, abs=1e-6)


def test_tuning_duration_is_checked():
    """Below 1 s the config is refused; longer than the experiment only the tuner refuses it, so that a shorter
    experiment (a quick simulate or Monte Carlo of physics.toml, whose tuning horizon is 8 s) still runs."""
    from tuning.problem import make_problem

    with pytest.raises(ConfigError, match=r"^tuning.duration_s must be >= 1 s"):
        load_config(PHYSICS, ["tuning.duration_s=0.5"])
    with pytest.raises(ConfigError, match=r"^tuning.duration_s must be <= experiment.duration_s \(20 s\), got 30"):
        make_problem(load_config(PHYSICS, ["tuning.duration_s=30.0"]))
    cfg = load_config(PHYSICS, ["experiment.duration_s=4.0"])   # tuning.duration_s = 8: fine until tuned
    with pytest.raises(ConfigError, match=r"^tuning.duration_s must be <= experiment.duration_s \(4 s\), got 8"):
        make_problem(cfg)


def test_identify_accepts_the_arx_paper_config(capsys, tmp_path):
    """identify's help points at configs/paper.toml: the ARX-only perturbation families are left out
    of identified.toml (it simulates the physics plant), and said so."""
    from ngmpc_jax.config import LINEAR_ONLY_FAMILIES

    out = tmp_path / "ident"
    rc = main(["identify", str(PAPER), "--out", str(out), "--samples", "400"])
    assert rc == 0, capsys.readouterr().err
    cfg = load_config(out / "identified.toml")
    assert cfg.plant.kind == "physics"
    raw = tomllib.loads((out / "identified.toml").read_text())
    assert not set(raw.get("perturbations", {})) & set(LINEAR_ONLY_FAMILIES)
    assert "Left out of [perturbations]" in (out / "identified.toml").read_text()
    head = (out / "identification.csv").read_text().splitlines()[0]
    assert head == "k,time_s,u_pwm,y_mm,y_sim_mm"


def test_reproduce_paper_on_the_physics_plant(capsys, tmp_path):
    import csv

    rc = main(["reproduce-paper", str(PHYSICS), "--out", str(tmp_path / "rp"), "--no-tune-baselines",
               "--set", "experiment.duration_s=4.0"])
    assert rc == 0, capsys.readouterr().err
    rows = list(csv.DictReader(open(tmp_path / "rp" / "table2.csv")))
    assert len(rows) == 12 and {r["plant"] for r in rows} == {"physics"}
    assert not (tmp_path / "rp" / "paper_calibrated.toml").exists()  # the linear calibration does not apply
    # the CMPC rows are what `ngmpc simulate` gives on the physics plant
    capsys.readouterr()
    main(["simulate", str(PHYSICS), "--controller", "cmpc", "--json", "--set", "experiment.duration_s=4.0"])
    sim = {r["distance_mm"]: r for r in json.loads(capsys.readouterr().out)["results"]}
    for r in rows:
        if r["controller"] == "CMPC":
            assert float(r["t_r_s"]) == pytest.approx(sim[float(r["distance_mm"])]["rise_time_s"], rel=1e-12)


def test_calibrate_physics_script(tmp_path):
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "scripts/calibrate_physics.py", str(PHYSICS), "--n", "2", "--out",
                        str(tmp_path / "cal")], capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert p.returncode == 0, p.stderr
    import csv

    rows = list(csv.DictReader(open(tmp_path / "cal" / "candidates.csv")))
    assert len(rows) == 2
    best = load_config(tmp_path / "cal" / "best.toml")
    assert best.plant.kind == "physics"
    # candidate 0 is the config's own [physics_plant]: its fit is the one the identification gives
    from ngmpc_jax.identification import identify
    from ngmpc_jax.scenarios import simulated_plant

    cfg = load_config(PHYSICS)
    zero = next(r for r in rows if float(r["coulomb_N"]) == cfg.physics_plant.coulomb_N)
    assert float(zero["fit_pct"]) == pytest.approx(identify(simulated_plant(cfg)).fit_pct, rel=1e-9)
