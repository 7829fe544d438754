"""The population and hybrid tuners, the robust-stability term and the generalisation check:
against known optima, per-candidate evaluations, the Jury test and hand-computed ranges."""

import contextlib
import math
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ngmpc_jax as ng
from tuning.generalisation import OOD_FACTOR, widen
from tuning.population import CMAES, batched_loss, flatten, population_search, uniform_explorer, unflatten
from tuning.problem import make_problem

from .conftest import PAPER

SHORT = ("experiment.duration_s=2.0", "tuning.n_plants=3")


def _cfg(*overrides):
    return ng.load_config(PAPER, list(overrides))


@pytest.mark.parametrize("n", [2, 8, 20])
def test_cmaes_finds_the_minimum_of_an_ill_conditioned_quadratic(n):
    """f(x) = sum 10^(6 i/(n-1)) (x_i - 1)^2 (condition 1e6): CMA-ES must learn the scaling."""
    scale = 10.0 ** (6.0 * np.arange(n) / max(n - 1, 1))
    f = lambda X: np.sum(scale * (X - 1.0) ** 2, axis=-1)  # noqa: E731
    es = CMAES(np.zeros(n), 1.0, seed=3)
    for _ in range(400 + 60 * n):
        X = es.ask()
        es.tell(X, f(X))
    assert np.max(np.abs(es.mean - 1.0)) < 1e-4


def test_cmaes_is_deterministic_for_a_seed():
    runs = []
    for _ in range(2):
        es = CMAES(np.ones(4), 0.5, 16, seed=11)
        for _ in range(5):
            X = es.ask()
            es.tell(X, np.sum(X**2, axis=1))
        runs.append(es.mean.copy())
    assert np.array_equal(runs[0], runs[1])


def test_flatten_round_trips():
    theta = {"k": np.asarray(0.3), "poles": np.asarray([0.1, -0.2, 0.4, 0.0])}
    x = flatten(theta)
    back = unflatten(np.stack([x, 2 * x]), theta)
    assert np.array_equal(np.asarray(back["poles"])[1], 2 * theta["poles"]) and np.shape(back["k"]) == (2,)


def test_batched_evaluation_equals_one_candidate_at_a_time():
    prob = make_problem(_cfg(*SHORT))
    data, theta0 = prob.data(), prob.theta0()
    X = flatten(theta0)[None] + 0.4 * np.random.default_rng(0).standard_normal((6, flatten(theta0).size))
    f, ok, _ = batched_loss(prob.loss, prob.certified)(unflatten(X, theta0), data)
    single = jax.jit(prob.loss)
    for i in range(6):
        loss, terms = single(unflatten(X[i], theta0), data)
        assert float(f[i]) == pytest.approx(float(loss), rel=1e-12)
        assert bool(ok[i]) == bool(prob.certified(terms))


def test_population_search_recovers_planted_gains():
    """Targets made by (k, R) = (3, 0.5); the search starts at (1, 0.05) and must land near the truth."""
    from tuning.params import TuningSpace, to_params, to_theta

    cfg = _cfg("experiment.duration_s=1.5")
    plant = ng.plant_from_config(cfg.plant)
    static = ng.static_from_config(cfg)
    dist = jnp.asarray([40.0, 120.0])
    loop = ng.LoopSpec("ng-cmpc", static, 150, cfg.plant.Ts, trajectories=True)
    truth = ng.params_from_config(cfg)._replace(k=jnp.asarray(3.0), R=jnp.asarray(0.5))
    target = ng.rollout(loop, truth, dist, plant).ys
    space = TuningSpace(tuned=("k", "R"))
    base = ng.params_from_config(cfg)._replace(k=jnp.asarray(1.0), R=jnp.asarray(0.05))

    def loss(theta, _data):
        ys = ng.rollout(loop, to_params(theta, base, space), dist, plant).ys
        v = jnp.mean((ys - target) ** 2)
        return v, v

    res = population_search(loss, lambda aux: jnp.isfinite(aux), to_theta(base, space), None, popsize=16,
                            generations=40, sigma0=1.0, seed=0)
    p = to_params(res.theta, base, space)
    assert float(p.k) == pytest.approx(3.0, rel=2e-2) and float(p.R) == pytest.approx(0.5, rel=2e-2)


def test_uniform_explorer_spreads_over_the_bounds():
    from tuning.params import TuningSpace, to_params

    space = TuningSpace()
    base = ng.params_from_config(_cfg())
    theta0 = make_problem(_cfg(*SHORT)).theta0()
    X = uniform_explorer(theta0)(np.random.default_rng(1), 4000)
    p = to_params(unflatten(X, theta0), base, space)
    k = np.asarray(p.k)
    lo, hi = space.k
    # log-uniform: the median of log k sits in the middle of [log lo, log hi]
    assert np.median(np.log(k)) == pytest.approx(0.5 * (np.log(lo) + np.log(hi)), abs=0.1)
    poles = np.asarray(p.poles)
    assert np.all(np.diff(poles, axis=1) > 0) and poles.min() >= space.poles[0] and poles.max() <= space.poles[1]


@pytest.mark.slow
def test_hybrid_and_population_return_certified_gains_no_worse_than_the_start():
    from tuning.tune import run_tuner

    for method in ("population", "hybrid"):
        cfg = _cfg(*SHORT, f'tuning.method="{method}"', "tuning.population=8", "tuning.generations=3",
                   "tuning.steps=3", "tuning.restarts=2")
        prob = make_problem(cfg)
        res, pop = run_tuner(prob, cfg)
        loss0, terms0 = jax.jit(prob.loss)(prob.theta0(), prob.data())
        assert res.loss <= float(loss0) + 1e-12 and pop.generations == 3
        _, terms = jax.jit(prob.loss)(res.theta, prob.data())
        assert bool(prob.certified(terms))


def test_robust_radius_is_the_jury_test(paper_cfg):
    """The objective's robust radius crosses 1 exactly where the Monte Carlo's Jury test says unstable."""
    from ngmpc_jax.scenarios import draw_scenarios, linear_plants
    from ngmpc_jax.stability import perturbed_loop_stable
    from tuning.objective import robust_radius

    params = ng.params_from_config(paper_cfg)._replace(R=jnp.asarray(0.0011), alpha=jnp.asarray(0.0),
                                                         k=jnp.asarray(1.2), e_max=jnp.asarray(0.012),
                                                         poles=jnp.asarray([0.62, 0.6201, 0.6202, 0.621]))
    d = ng.make_design(ng.plant_from_config(paper_cfg.plant), params, ng.static_from_config(paper_cfg))
    Ap, Bp, Cp, gain, delay = linear_plants(paper_cfg, draw_scenarios(paper_cfg, 600, 1000))
    jury = perturbed_loop_stable(d, Ap, Bp, Cp, gain, delay)
    assert 0 < np.sum(~jury) < 600   # these aggressive gains are unstable on some plants
    lin = {"Ap": jnp.asarray(Ap), "Bp": jnp.asarray(Bp), "Cp": jnp.asarray(Cp), "gain": jnp.asarray(gain),
           "delay": jnp.asarray(delay, jnp.int32)}
    rho = np.array([float(robust_radius(d, jax.tree.map(lambda a, i=i: a[i:i + 1], lin), int(delay.max())))
                    for i in range(600)])
    assert np.array_equal(rho < 1.0, jury)


def test_widen_moves_every_range_away_from_its_nominal_value(paper_cfg):
    w = widen(paper_cfg)
    get = lambda c, f: c.perturbations.get(f)  # noqa: E731
    g0, g1 = get(paper_cfg, "gain"), get(w, "gain")   # uniform [0.75, 1.15] about 1
    assert g1.low == pytest.approx(1 - OOD_FACTOR * 0.25) and g1.high == pytest.approx(1 + OOD_FACTOR * 0.15)
    dz0, dz1 = get(paper_cfg, "deadzone_extend"), get(w, "deadzone_extend")   # about 0, never negative
    assert dz1.low == 0.0 and dz1.high == pytest.approx(OOD_FACTOR * dz0.high)
    ps = get(w, "pole_shift")
    assert ps.std == pytest.approx(OOD_FACTOR * get(paper_cfg, "pole_shift").std)
    assert max(get(w, "delay").values) > max(get(paper_cfg, "delay").values)
    assert get(w, "noise_std_mm") == get(paper_cfg, "noise_std_mm")  # fixed values stay
    assert g0.low == 0.75  # the config itself is untouched


def test_generalisation_report_section(paper_cfg):
    from tuning.generalisation import generalisation, generalisation_md

    cfg = ng.load_config(PAPER, ["experiment.duration_s=2.0", "tuning.holdout_n=16", "montecarlo.envelope_scenarios=0"])
    p = ng.params_from_config(cfg)
    g = generalisation(cfg, p, p._replace(R=jnp.asarray(0.05)))
    assert set(g["held_out"]) == {"start", "start, k = 0", "tuned"} and g["ood_seed"] == g["seed"] + 1
    text = "\n".join(generalisation_md(g))
    assert "widened 1.5x" in text and "start, k = 0" in text
    for where in ("held_out", "ood"):
        assert set(g["verdict"][where].values()) <= {"beats both", "ties", "does not beat both"}
    assert math.isfinite(g["held_out"]["tuned"]["failure_rate"])


@pytest.mark.slow  # heavy (the default suite stays under 15 min); .ci/run runs it
def test_gain_schedule_is_the_weighted_mean_of_separate_problems():
    """Each group's parameter set only affects its own distances: the schedule's objective equals
    the scenario-weighted mean of separate single-distance-group problems (built independently),
    with different parameters per group; with one group it is the plain problem's."""
    from ngmpc_jax.config import replace
    from tuning.schedule import make_schedule, split_distances

    cfg = _cfg(*SHORT, "experiment.distances_mm=[40.0, 80.0, 120.0, 160.0]")
    plain = make_problem(cfg)
    one = make_schedule(cfg, 1)
    a = float(plain.loss(plain.theta0(), plain.data())[0])
    b = float(one.loss(one.theta0(), one.data())[0])
    assert a == pytest.approx(b, rel=1e-12)

    sched = make_schedule(cfg, 2)
    assert split_distances([160, 40, 120, 80], 2) == [[40.0, 80.0], [120.0, 160.0]]
    theta = sched.theta0()
    theta[sched.names[1]] = {k: v + 0.3 for k, v in theta[sched.names[1]].items()}
    assert flatten(theta).size == 16
    loss, terms = jax.jit(sched.loss)(theta, sched.data())
    ref = []
    for name, group in zip(sched.names, ([40.0, 80.0], [120.0, 160.0])):
        p = make_problem(replace(cfg, {"experiment.distances_mm": group}))
        ref.append(float(p.loss(theta[name], p.data())[0]))
    assert float(loss) == pytest.approx(0.5 * ref[0] + 0.5 * ref[1], rel=1e-12)
    assert ref[0] != pytest.approx(ref[1], rel=1e-6)
    with pytest.raises(ng.ConfigError, match="divisible"):
        split_distances([1.0, 2.0, 3.0], 2)


_TWO_DEVICE_EVALUATION = """
import jax, numpy as np
import ngmpc_jax as ng
from tuning.problem import make_problem
from tuning.population import batched_loss, flatten, unflatten
assert len(jax.devices()) == 2
prob = make_problem(ng.load_config("configs/paper.toml", ["experiment.distances_mm=[40.0, 80.0, 120.0, 160.0]"]))
th = prob.theta0()
X = unflatten(np.tile(flatten(th), (24, 1)) + 0.05 * np.random.default_rng(0).standard_normal((24, 8)), th)
two = np.asarray(batched_loss(prob.loss, prob.certified)(X, prob.data())[0])
one = np.asarray(batched_loss(prob.loss, prob.certified, devices=jax.devices()[:1])(X, prob.data())[0])
print("ok", float(np.max(np.abs(two - one))), float(np.ptp(two)))
"""


def test_a_generation_on_two_host_devices_finishes_and_equals_one_device():
    """Sharded over two host CPU devices (the default), the batched evaluation once deadlocked on
    every try: both intra-op threads waited inside a batched LAPACK geev (ParallelBatchMap) for
    work no thread was left to run. With the eigenvalues one matrix per call it finishes, and
    gives one device's numbers exactly."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    try:
        env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
        p = subprocess.run([sys.executable, "-c", _TWO_DEVICE_EVALUATION], cwd=root, capture_output=True, text=True,
                           timeout=240, env=env)
    except subprocess.TimeoutExpired:
        pytest.fail("the batched evaluation on two host devices did not finish in 240 s (the geev deadlock)")
    assert p.returncode == 0, p.stderr[-2000:]
    word, diff, spread = p.stdout.split()
    assert word == "ok" and float(diff) == 0.0 and float(spread) > 1e-6   # distinct candidates, identical numbers


def test_spectral_radius_matches_numpy_and_central_differences():
    """The one-matrix-per-call spectral radius against NumPy's eigenvalues (stacked, under vmap),
    and its derivative (the custom rule) against central differences."""
    from ngmpc_jax.stability import one_matrix_per_call, spectral_radius

    rng = np.random.default_rng(3)
    M = 0.45 * rng.standard_normal((3, 4, 7, 7))
    ref = np.max(np.abs(np.linalg.eigvals(M)), axis=-1)
    np.testing.assert_allclose(np.asarray(spectral_radius(M)), ref, rtol=1e-13)
    with one_matrix_per_call():
        np.testing.assert_allclose(np.asarray(jax.jit(spectral_radius)(M)), ref, rtol=1e-13)
        np.testing.assert_allclose(np.asarray(jax.jit(jax.vmap(jax.vmap(spectral_radius)))(M)), ref, rtol=1e-13)
    w = np.linalg.eigvals(M)
    dominant = np.take_along_axis(w, np.abs(w).argmax(-1)[..., None], -1)[..., 0]
    assert np.any(np.abs(dominant.imag) > 1e-3) and np.any(np.abs(dominant.imag) < 1e-12)  # complex pairs and real
    D = rng.standard_normal(M.shape)
    h = 1e-6
    fd = (np.max(np.abs(np.linalg.eigvals(M + h * D)), -1) - np.max(np.abs(np.linalg.eigvals(M - h * D)), -1)) / (2 * h)
    for sequential in (False, True):
        with one_matrix_per_call() if sequential else contextlib.nullcontext():
            _, jv = jax.jvp(spectral_radius, (jnp.asarray(M),), (jnp.asarray(D),))
            g = jax.grad(lambda m: jnp.sum(spectral_radius(m) ** 2))(jnp.asarray(M))
        np.testing.assert_allclose(np.asarray(jv), fd, rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(float(jnp.sum(g * D)), float(np.sum(2 * ref * fd)), rtol=1e-6)


def test_a_generation_calls_lapack_one_matrix_at_a_time(paper_cfg):
    """No batched geev in a generation's program traced as a sharded batched_loss traces it
    (the deadlock's precondition): every eig in the jaxpr of the vmapped objective takes one
    (n, n) matrix."""
    import re

    from ngmpc_jax.stability import one_matrix_per_call

    prob = make_problem(paper_cfg)
    th = prob.theta0()
    X = unflatten(np.tile(flatten(th), (6, 1)), th)
    with one_matrix_per_call():
        jaxpr = str(jax.make_jaxpr(jax.vmap(lambda t: prob.loss(t, prob.data())[0]))(X))
    calls = [line for line in jaxpr.splitlines() if "= eig[" in line]
    assert calls, "the objective computes no eigenvalues: the test no longer guards anything"
    for line in calls:
        out = line.split("=")[0].split()
        assert all(re.fullmatch(r"\w+:c128\[\d+(,\d+)?\]", o) for o in out), line


def test_flatten_follows_the_reference_key_order():
    """A theta that went through jax.tree.map (the gradient tuner's) has its dict keys sorted;
    flattened against theta0 it is the same vector, so the hybrid's tuned objective is evaluated
    at the tuned gains and not at a permutation of them."""
    prob = make_problem(ng.load_config(PAPER))
    th = prob.theta0()
    mapped = jax.tree.map(lambda x: np.asarray(x) + 0.0, th)
    assert list(mapped) != list(th)  # the premise: jax reorders the keys
    np.testing.assert_array_equal(flatten(mapped, th), flatten(th))
    round_trip = unflatten(flatten(mapped, th), th)
    for k in th:
        np.testing.assert_array_equal(np.asarray(round_trip[k]), np.asarray(th[k]))
