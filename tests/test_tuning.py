"""The tuner (issue 5): objective gradients, planted recovery, grid search, Pareto front, CLI.

References are independent of the code under test: central finite differences,
``scipy.linalg.solve_discrete_lyapunov``, NumPy eigenvalues of the full closed loop,
``itertools.product``, brute-force dominance, and the known parameters of a planted
problem.
"""

import itertools
import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from jax.test_util import check_grads

import ngmpc_jax as ng
from ngmpc_jax.config import load_config
from ngmpc_jax.stability import closed_loop_matrix
from tuning.grid import grid_points, grid_search, pareto_front
from tuning.objective import noise_gain, stability_radii
from tuning.params import TuningSpace, to_params, to_theta
from tuning.problem import make_problem
from tuning.tune import certify, with_params
from tuning.tuner import OptimiserSettings, optimise, restart_starts

from .conftest import PAPER, ROOT

SHORT = ["experiment.duration_s=0.6"]


def _cfg(*overrides):
    return load_config(PAPER, list(overrides))


# ----------------------------------------------------------------------------------------
# Objective pieces against independent references
# ----------------------------------------------------------------------------------------


def test_noise_gain_matches_lyapunov(paper_design):
    plant, params, static, d = paper_design
    Acl = np.asarray(closed_loop_matrix(plant, d, 1.0))
    n = plant.Ap.shape[0]
    E = np.concatenate([np.zeros(n), np.asarray(d.K_obs), [0.0]])
    X = scipy.linalg.solve_discrete_lyapunov(Acl, np.outer(E, E))
    c = Acl[-1]
    assert float(noise_gain(plant, d)) == pytest.approx(np.sqrt(c @ X @ c), rel=1e-9)


def test_noise_gain_is_the_u_response_of_the_loop(paper_cfg):
    """The H2 norm equals the root sum of squares of u after a unit measurement impulse,
    simulated in a plain loop (CMPC: k_nl = 1, far from the input limits)."""
    from .reference import augment

    plant = ng.plant_from_config(paper_cfg.plant)
    p = ng.controllers.get("cmpc").params(paper_cfg)
    d = ng.make_design(plant, p, ng.static_from_config(paper_cfg))
    Ap, Bp, Cp = (np.asarray(x) for x in plant)
    A, B, C = augment(Ap, Bp, Cp)
    K, Ko = np.asarray(d.K_mpc), np.asarray(d.K_obs)
    xp, xh, u_prev, ss = np.zeros(3), np.zeros(4), 0.0, 0.0
    for t in range(4000):
        y = float(Cp.ravel() @ xp) + (1.0 if t == 0 else 0.0)
        du = -float(K @ xh)
        u = u_prev + du
        ss += u * u
        xp = Ap @ xp + Bp.ravel() * u
        xh = A @ xh + B.ravel() * du + Ko * (y - xh[-1])
        u_prev = u
    assert float(noise_gain(plant, d)) == pytest.approx(np.sqrt(ss), rel=1e-6)


@pytest.mark.parametrize("k", [0.0, 12.0, 20.0])
def test_stability_radii_match_full_loop_eigenvalues(paper_design, k):
    plant, params, static, _ = paper_design
    p = params._replace(k=jnp.asarray(k), poles=jnp.array([0.3, 0.35, 0.4, 0.45]))
    d = ng.make_design(plant, p, static)
    rho, rho_knl = stability_radii(d, p, 0.2)
    g = 1.2 * float(np.cosh(k * 0.1))
    for got, gain in ((rho, 1.0), (rho_knl, g)):
        want = np.max(np.abs(np.linalg.eigvals(np.asarray(closed_loop_matrix(plant, d, gain)))))
        assert float(got) == pytest.approx(want, rel=1e-9)


# ----------------------------------------------------------------------------------------
# Gradients of the whole objective
# ----------------------------------------------------------------------------------------


@pytest.mark.slow  # heavy (the default suite stays under 15 min); .ci/run runs it
def test_objective_check_grads_short_horizon():
    prob = make_problem(_cfg(*SHORT), n_plants=2)
    theta = prob.theta0()
    data = prob.data()
    check_grads(lambda t: prob.loss(t, data)[0], (theta,), order=1, modes=("fwd", "rev"), eps=1e-6)


def test_objective_gradient_matches_central_differences_full_horizon():
    """Reverse-mode gradient against central differences on the full 20 s horizon, with
    perturbed plants (gain, poles, dead-zones, delay, noise, end stops). Stiction and Coulomb
    friction are left out: stick-slip makes the loop discontinuous in the gains, so central
    differences there depend on the step size (README, 'Gradients and friction')."""
    prob = make_problem(_cfg("perturbations.stiction=0.0", "perturbations.coulomb=0.0"), n_plants=3)
    theta = prob.theta0()
    data = prob.data()
    f = jax.jit(lambda t: prob.loss(t, data)[0])
    g = jax.jit(jax.grad(lambda t: prob.loss(t, data)[0]))(theta)
    h = 1e-5
    for name, x in theta.items():
        x = np.asarray(x)
        for idx in np.ndindex(x.shape):
            e = np.zeros_like(x)
            e[idx] = h
            fd = (float(f({**theta, name: x + e})) - float(f({**theta, name: x - e}))) / (2 * h)
            got = float(np.asarray(g[name])[idx])
            assert got == pytest.approx(fd, rel=2e-3, abs=1e-6), (name, idx, got, fd)


def test_forward_and_reverse_gradients_agree():
    from tuning.tuner import value_and_grad

    prob = make_problem(_cfg("experiment.duration_s=2.0"), n_plants=2)
    theta, data = prob.theta0(), prob.data()
    loss = lambda t: prob.loss(t, data)  # noqa: E731
    (lf, _), gf = jax.jit(value_and_grad(loss, "forward"))(theta)
    (lr, _), gr = jax.jit(value_and_grad(loss, "reverse"))(theta)
    assert float(lf) == float(lr)
    for k in theta:
        np.testing.assert_allclose(np.asarray(gf[k]), np.asarray(gr[k]), rtol=1e-6, atol=1e-10)


# ----------------------------------------------------------------------------------------
# The optimiser: planted problem, determinism, best certified iterate
# ----------------------------------------------------------------------------------------


def _planted(cfg, truth: ng.Params, space: TuningSpace, steps: int):
    """Loss: squared distance of the nominal step responses from those of ``truth``."""
    plant = ng.plant_from_config(cfg.plant)
    static = ng.static_from_config(cfg)
    dist = jnp.asarray(cfg.experiment.distances_mm)

    def traj(p):
        return ng.rollout(ng.LoopSpec("ng-cmpc", static, steps, cfg.plant.Ts, trajectories=True), p, dist, plant).ys

    target = traj(truth)
    base = ng.params_from_config(cfg)

    def loss(theta, data):
        y = traj(to_params(theta, base, space))
        return jnp.mean(((y - data) / dist[:, None]) ** 2) * 1e4, jnp.asarray(0.0)

    return loss, target


def test_planted_parameters_are_recovered():
    """Data from known (k, R) = (3, 0.5) (e_max = 0.5 mm, alpha = 0.1); the tuner starts at
    (1, 0.05) and must find them within 0.1 %. (alpha is left out: over these responses it
    trades almost exactly against R, e.g. (R, alpha) = (0.505, 0.347) fits the data of
    (0.5, 0.4) to a loss of 2e-8, so it is not identifiable from them.)"""
    cfg = _cfg("nonlinear_gain.e_max=0.5", "nonlinear_gain.k=1.0", "mpc.R=0.05")
    space = TuningSpace(tuned=("k", "R"))
    truth = ng.params_from_config(cfg)._replace(k=jnp.asarray(3.0), R=jnp.asarray(0.5))
    loss, target = _planted(cfg, truth, space, steps=200)
    theta0 = restart_starts(to_theta(ng.params_from_config(cfg), space), 1, 0.0, 0)
    s = OptimiserSettings(learning_rate=0.1, steps=300, restarts=1, patience=300, schedule="cosine")
    res = optimise(loss, theta0, target, s, certified=lambda aux: jnp.asarray(True), progress=False)
    p = to_params(res.theta, ng.params_from_config(cfg), space)
    for name, want in (("k", 3.0), ("R", 0.5)):
        assert float(getattr(p, name)) == pytest.approx(want, rel=1e-3), name
    start = to_params({k: v[0] for k, v in theta0.items()}, ng.params_from_config(cfg), space)
    assert abs(float(start.k) - 3.0) > 1.5 and float(start.R) < 0.1  # it did start elsewhere


@pytest.mark.slow  # heavy (the default suite stays under 15 min); .ci/run runs it
def test_tuner_is_deterministic_and_keeps_the_best_certified_iterate():
    prob = make_problem(_cfg(*SHORT, "tuning.restarts=2"), n_plants=1)
    s = OptimiserSettings(steps=6, restarts=2, patience=100)
    th0 = restart_starts(prob.theta0(), 2, 1.0, 3)
    a = optimise(prob.loss, th0, prob.data(), s, certified=prob.certified, progress=False)
    b = optimise(prob.loss, th0, prob.data(), s, certified=prob.certified, progress=False)
    assert a.loss == b.loss and all(np.array_equal(a.theta[k], b.theta[k]) for k in a.theta)
    ok = np.array([h["ok"] for h in a.history])
    losses = np.array([h["loss"] for h in a.history])
    want = np.min(np.where(ok, losses, np.inf))
    assert a.loss == want
    i, k = a.restart, a.step
    assert all(np.array_equal(a.theta[n], a.history[k]["theta"][n][i]) for n in a.theta)


@pytest.mark.slow  # heavy (the default suite stays under 15 min); .ci/run runs it
def test_plateau_stops_early():
    prob = make_problem(_cfg(*SHORT), n_plants=0)
    s = OptimiserSettings(steps=200, restarts=1, patience=3, learning_rate=1e-9, schedule="constant")
    res = optimise(prob.loss, restart_starts(prob.theta0(), 1, 0.0, 0), prob.data(), s,
                   certified=prob.certified, progress=False)
    assert res.stopped_early and res.steps_run == 4


# ----------------------------------------------------------------------------------------
# Grid search and the Pareto front
# ----------------------------------------------------------------------------------------


def test_pareto_front_against_brute_force():
    rng = np.random.default_rng(5)
    X = rng.integers(0, 6, (300, 3)).astype(float)
    X[7] = np.nan
    want = np.array([np.all(np.isfinite(x)) and not any(np.all(y <= x) and np.any(y < x) for y in X if np.all(np.isfinite(y)))
                     for x in X])
    np.testing.assert_array_equal(pareto_front(X), want)


def test_grid_points_cartesian_and_random():
    cfg = _cfg("tuning.grid={k = [1.0, 2.0, 3.0], R = {low = 0.01, high = 1.0, n = 3, scale = 'log'}}")
    pts = grid_points(cfg)
    want = list(itertools.product([1.0, 2.0, 3.0], [0.01, 0.1, 1.0]))
    np.testing.assert_allclose(np.stack([pts["k"], pts["R"]], 1), want)
    cfg = _cfg("tuning.grid={mode = 'random', samples = 500, alpha = {low = 0.1, high = 0.5, n = 2}}")
    a = grid_points(cfg)["alpha"]
    assert a.size == 500 and a.min() >= 0.1 and a.max() <= 0.5 and abs(a.mean() - 0.3) < 0.02


def test_grid_scores_match_the_tuner_objective():
    cfg = _cfg(*SHORT, "tuning.grid={R = [0.05, 0.3], alpha = [0.1, 0.5], chunk_size = 3}")
    res = grid_search(cfg, progress=False, n_plants=2)
    prob = make_problem(cfg, n_plants=2)
    base = prob.base
    for i in range(res.n_points):
        p = base._replace(R=jnp.asarray(res.columns["R"][i]), alpha=jnp.asarray(res.columns["alpha"][i]))
        want = float(prob.loss_of_params(p, prob.data())[0])
        assert res.columns["objective"][i] == pytest.approx(want, rel=1e-10)


@pytest.mark.slow  # heavy (the default suite stays under 15 min); .ci/run runs it
def test_gradient_gets_within_two_percent_of_the_best_grid_point():
    """On a 2-parameter grid (R, alpha) over 3 s responses of the nominal and 4 perturbed plants
    (friction included), the gradient tuner's objective is within 2 % of (or below) the best of
    15 x 15 grid points. Friction makes the objective rough, so the tuner takes 4 restarts and
    a bolder step (0.3) than the paper default."""
    over = ["experiment.duration_s=3.0", "tuning.tuned=['R', 'alpha']", "tuning.R=[0.01, 2.0]",
            "tuning.alpha=[0.0, 0.8]",
            "tuning.grid={R = {low = 0.01, high = 2.0, n = 15, scale = 'log'}, alpha = {low = 0.0, high = 0.8, n = 15}}"]
    cfg = _cfg(*over)
    grid = grid_search(cfg, progress=False, n_plants=4)
    best = np.nanmin(np.where(grid.columns["certified"] > 0, grid.columns["objective"], np.nan))
    prob = make_problem(cfg, n_plants=4)
    s = OptimiserSettings(steps=200, restarts=4, learning_rate=0.3, patience=60)
    res = optimise(prob.loss, restart_starts(prob.theta0(), 4, 1.0, 0), prob.data(), s,
                   certified=prob.certified, progress=False)
    assert res.loss <= 1.02 * best, (res.loss, best)


# ----------------------------------------------------------------------------------------
# Certification, config and CLI
# ----------------------------------------------------------------------------------------


def test_certify_against_design_summary(paper_cfg):
    c = certify(paper_cfg, ng.params_from_config(paper_cfg))
    from ngmpc_jax.experiment import design_summary

    s = design_summary(paper_cfg)
    assert c["spectral_radius"] == pytest.approx(s["closed_loop_spectral_radius"], rel=1e-12)
    assert c["knl_stability_bound"] == pytest.approx(s["knl_stability_bound"], abs=0.01)
    assert c["certified"]
    bad = ng.params_from_config(paper_cfg)._replace(k=jnp.asarray(20.0))   # cosh(2) = 3.76; 1.2 x 3.76 > 4.46
    assert not certify(paper_cfg, bad)["k_nl_ok"]


def test_with_params_round_trips(paper_cfg):
    p = ng.params_from_config(paper_cfg)._replace(k=jnp.asarray(3.5), poles=jnp.array([0.2, 0.3, 0.4, 0.5]))
    cfg = with_params(paper_cfg, p)
    assert cfg.nonlinear_gain.k == 3.5 and cfg.observer.poles == (0.2, 0.3, 0.4, 0.5)
    assert cfg.plant == paper_cfg.plant and cfg.perturbations == paper_cfg.perturbations
    assert cfg.tuning == paper_cfg.tuning


@pytest.mark.parametrize("override, message", [
    ("tuning.cvar_beta=1.5", "tuning.cvar_beta must be in (0, 1), got 1.5"),
    ("tuning.tuned=['k', 'Np']", "tuning.tuned: 'Np' is not tunable"),
    ("tuning.R=[1.0, 0.5]", "tuning.R must be [low, high] with low < high"),
    ("tuning.holdout_seed=1", "tuning.holdout_seed must differ from tuning.seed"),
    ("tuning.weights={itae = -1}", "tuning.weights.itae must be >= 0, got -1"),
    ("tuning.grid={k = {low = 1, high = 2}}", "tuning.grid.k.n is missing"),
    ("tuning.optimizer='lbfgs'", "tuning.optimizer must be 'adam' or 'sgd', got 'lbfgs'"),
    ("tuning.k=[20.0, 40.0]", "tuning.k bounds [20, 40] must strictly contain the start nonlinear_gain.k = 12"),
])
def test_bad_tuning_config_one_line_exit_2(tmp_path, override, message):
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "ngmpc_cli", "tune", str(PAPER), "--set", override,
                           "--out", str(out), "--no-progress"], capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], proc.stderr
    assert not out.exists()


def test_cli_tune_and_grid_write_their_files(tmp_path):
    sets = ["experiment.duration_s=1.0", "tuning.steps=4", "tuning.n_plants=2", "tuning.holdout_n=8",
            "tuning.restarts=2", "montecarlo.envelope_scenarios=4"]
    args = [a for s in sets for a in ("--set", s)]
    out = tmp_path / "tune"
    proc = subprocess.run([sys.executable, "-m", "ngmpc_cli", "tune", str(PAPER), *args, "--out", str(out),
                           "--no-progress"], capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    assert "robust objective" in proc.stdout and len(proc.stdout.strip().splitlines()) == 1
    for f in ("tuned.toml", "history.csv", "loss.png", "step_responses.png", "report.md", "summary.json"):
        assert (out / f).stat().st_size > 0, f
    header = (out / "history.csv").read_text().splitlines()[0].split(",")
    assert header[:10] == ["step", "loss", "k", "e_max", "R", "alpha", "pole_0", "pole_1", "pole_2", "pole_3"]
    tuned = load_config(out / "tuned.toml")
    summary = json.loads((out / "summary.json").read_text())
    assert tuned.nonlinear_gain.k == pytest.approx(summary["tuned"]["k"])
    assert summary["holdout"]["tuned"]["seed"] == 1000 and summary["holdout"]["tuned"]["n_scenarios"] == 8
    report = (out / "report.md").read_text()
    assert "Held-out Monte Carlo" in report and "certified" in report
    # every command accepts tuned.toml
    for cmd in (["design"], ["simulate"]):
        p = subprocess.run([sys.executable, "-m", "ngmpc_cli", *cmd, str(out / "tuned.toml")],
                           capture_output=True, text=True, cwd=ROOT)
        assert p.returncode == 0, p.stderr
    gout = tmp_path / "grid"
    proc = subprocess.run([sys.executable, "-m", "ngmpc_cli", "grid", str(PAPER), "--set", "experiment.duration_s=1.0",
                           "--set", "tuning.n_plants=2", "--set", "tuning.grid={k = [4.0, 12.0], e_max = [0.05, 0.1, 0.2]}",
                           "--out", str(gout), "--no-progress"], capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    rows = (gout / "grid.csv").read_text().splitlines()
    assert len(rows) == 7 and rows[0].startswith("k,e_max,objective")
    assert (gout / "pareto.csv").read_text().splitlines()[0] == rows[0]
    assert (gout / "pareto.png").stat().st_size > 0
    # best.toml: the grid point of least objective (from grid.csv), in a config every command accepts
    import csv

    grid = list(csv.DictReader((gout / "grid.csv").open()))
    low = min(grid, key=lambda r: float(r["objective"]))
    best = load_config(gout / "best.toml")
    assert best.nonlinear_gain.k == float(low["k"]) and best.nonlinear_gain.e_max == float(low["e_max"])
    assert best.mpc.R == load_config(PAPER).mpc.R
    assert "written as best.toml" in proc.stdout
    tuned_text = (out / "tuned.toml").read_text()   # the source's comments kept, one line per value
    assert "# weight on eta; Q = C^T C" in tuned_text and "Ap = [[0.0, 1.0, 0.0]" in tuned_text
