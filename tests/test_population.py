"""The population and hybrid tuners, the robust-stability term and the generalisation check:
against known optima, per-candidate evaluations, the Jury test and hand-computed ranges."""

import contextlib
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ngmpc_jax as ng
from tuning.generalisation import OOD_FACTOR, widen
from tuning.population import (CMAES, Blocks, batched_loss, converged, flatten, population_search, uniform_explorer,
                               unflatten)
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
    tuned = p._replace(R=jnp.asarray(0.05))
    g = generalisation(cfg, p, tuned)
    assert set(g["held_out"]) == {"start", "start, k = 0", "tuned", "tuned, k = 0"} and g["ood_seed"] == g["seed"] + 1
    text = "\n".join(generalisation_md(g))
    assert "widened 1.5x" in text and "start, k = 0" in text and "with k = 0:" in text
    # The nonlinear gain's own row: the tuned gains with k = 0, against a Monte Carlo run here.
    from tuning.montecarlo import run_montecarlo, summarise

    direct = summarise(run_montecarlo(cfg, tuned._replace(k=jnp.asarray(0.0)), 16, cfg.tuning.holdout_seed),
                       controller="ng-cmpc", config=cfg.source, package_version="")
    assert g["held_out"]["tuned, k = 0"]["metrics"] == direct["metrics"]
    t, t0 = (g["held_out"][k]["failure_rate"] for k in ("tuned", "tuned, k = 0"))
    c, c0 = round(16 * t), round(16 * t0)   # failing plants of 16: one plant's difference is a tie
    assert g["gain_verdict"]["held_out"]["failure rate [%]"] == ("better" if c < c0 - 1 else "worse" if c > c0 + 1
                                                                 else "the same (within 1 % or 1 plant)")
    g0 = generalisation(cfg, p, tuned._replace(k=jnp.asarray(0.0)))   # tuned CMPC: no such row
    assert "tuned, k = 0" not in g0["held_out"] and "gain_verdict" not in g0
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
second = batched_loss(prob.loss, prob.certified, devices=jax.devices()[1:])(X, prob.data())[0]
assert second.devices() == {jax.devices()[1]}, second.devices()   # run on the device asked for
assert np.array_equal(np.asarray(second), one)
print("ok", float(np.max(np.abs(two - one))), float(np.ptp(two)))
"""


def test_a_generation_on_two_host_devices_finishes_and_equals_one_device():
    """Sharded over two host CPU devices (the default), the batched evaluation once deadlocked on
    every try: both intra-op threads waited inside a batched LAPACK geev (ParallelBatchMap) for
    work no thread was left to run. With the eigenvalues one matrix per call it finishes, and
    gives one device's numbers exactly."""
    import subprocess

    from .conftest import on_host_devices

    try:
        p = on_host_devices(_TWO_DEVICE_EVALUATION, timeout=240)
    except subprocess.TimeoutExpired:
        pytest.fail("the batched evaluation on two host devices did not finish in 240 s (the geev deadlock)")
    assert p.returncode == 0, p.stderr[-2000:]
    word, diff, spread = p.stdout.split()
    assert word == "ok" and float(diff) == 0.0 and float(spread) > 1e-6   # distinct candidates, identical numbers


@pytest.mark.slow  # 30 s; the paper plant's two-device generation stays in the default suite
def test_a_generation_on_two_host_devices_equals_one_device_on_the_physics_plant():
    """The same check on configs/physics.toml (stick-slip, delay, noise). When the evaluator ran as
    one shard_map program, which XLA compiles differently from the one-device program, 23 of 24
    losses differed here, by up to 5.5e-14, while paper.toml's were equal (2026-12-24). Each
    device now runs the one-device program on its share (sharding.per_device): equal bits."""
    from .conftest import on_host_devices

    code = _TWO_DEVICE_EVALUATION.replace('"configs/paper.toml", ["experiment.distances_mm=[40.0, 80.0, 120.0, 160.0]"]',
                                          '"configs/physics.toml"')
    assert code != _TWO_DEVICE_EVALUATION
    p = on_host_devices(code.replace("(24, 8)", "(24, len(flatten(th)))"), timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    word, diff, spread = p.stdout.split()
    assert word == "ok" and float(spread) > 1e-6
    assert float(diff) == 0.0, diff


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


def _numpy_evaluator(f_of_X, calls=None, blocks_of_X=None):
    """A batched evaluator (``population_search``'s ``evaluate``) over a plain NumPy function of
    the flat candidates ``X (P, n)``; ``calls`` collects each call's number of candidates."""
    def run(thetas, _data):
        X = np.asarray(thetas["x"], np.float64)
        if calls is not None:
            calls.append(len(X))
        f = f_of_X(X)
        aux = None if blocks_of_X is None else blocks_of_X(X)
        return f, np.isfinite(f), aux
    return run


def _rastrigin(X):
    return 10.0 * X.shape[-1] + np.sum(X**2 - 10.0 * np.cos(2 * np.pi * X), axis=-1)


def test_restarts_leave_a_local_minimum_and_keep_the_compiled_shape():
    """Rastrigin in 4-D (global minimum 0 at the origin, a local minimum at every integer
    point): one CMA-ES run from (3, 3, 3, 3) with a small population stops in a local minimum;
    IPOP restarts (population doubled each time, evaluated in pieces of the first population)
    reach the global one. The evaluator is only ever called with the first population's size."""
    theta0 = {"x": np.full(4, 3.0)}
    ends = {}
    for restarts in (0, 6):
        calls = []
        res = population_search(None, None, theta0, None, popsize=8, generations=3000, sigma0=1.0, seed=2,
                                evaluate=_numpy_evaluator(_rastrigin, calls), restarts=restarts)
        ends[restarts] = res
        assert set(calls) == {8}
        assert res.loss == pytest.approx(float(_rastrigin(flatten(res.theta)[None])[0]), abs=1e-12)
        assert res.evaluations == sum(calls)
    assert ends[0].restarts == 0 and ends[0].loss > 0.9          # a local minimum: f >= 0.99 at one unit off
    assert ends[6].restarts >= 1 and ends[6].loss < 1e-8
    assert np.max(np.abs(flatten(ends[6].theta))) < 1e-4
    lams = {}
    for h in ends[6].history:
        lams[h["run"]] = max(lams.get(h["run"], 0), h["lam"])
    assert all(lams[r] == 8 * 2**r for r in lams)


def test_converged_reads_the_stall_window():
    es = CMAES(np.zeros(8), 1.0, 24)
    w = es.window
    assert w == 10 + math.ceil(30 * 8 / 24)
    assert not converged(es, [1.0] * w)                       # not yet a whole window
    assert converged(es, [1.0] * (w + 1))                     # flat over the window
    assert not converged(es, list(np.linspace(2.0, 1.0, w + 1)))
    es.sigma = 1e-12
    assert converged(es, [2.0])                                # steps below 1e-8


def test_block_search_solves_a_separable_objective_faster_and_measures_its_best():
    """A schedule-like objective: 4 blocks of 4 numbers, f = sum_g w_g f_g(x_g), each f_g an
    ill-conditioned quadratic (condition 1e4) with its own optimum c_g (known). One search per
    block reaches f < 1e-10 in fewer generations than one search over all 16; the best it
    returns is a point it evaluated (its loss is f at that point, computed here), and it is c."""
    rng = np.random.default_rng(5)
    G, m = 4, 4
    c = rng.uniform(-2, 2, (G, m))
    s = 10.0 ** (4.0 * np.arange(m) / (m - 1))
    w = np.array([0.1, 0.2, 0.3, 0.4])

    def parts(X):
        Xb = X.reshape(len(X), G, m)
        return np.sum(s * (Xb - c) ** 2, axis=-1)            # (P, G)

    f = lambda X: parts(X) @ w                                 # noqa: E731
    blocks = Blocks((m,) * G, tuple(w), lambda aux: (aux, np.ones_like(aux, bool)))
    theta0 = {"x": np.zeros(G * m)}
    first = {}
    for name, bl in (("one", None), ("blocks", blocks)):
        res = population_search(None, None, theta0, None, popsize=12, generations=2000, sigma0=1.0, seed=0,
                                evaluate=_numpy_evaluator(f, blocks_of_X=parts), blocks=bl)
        first[name] = next(h["generation"] for h in res.history if h["best_loss"] < 1e-10)
        assert res.loss == pytest.approx(float(f(flatten(res.theta)[None])[0]), rel=1e-12, abs=1e-300)
        assert np.max(np.abs(flatten(res.theta) - c.ravel())) < 1e-4
    assert first["blocks"] < 0.7 * first["one"], first


@pytest.mark.slow  # heavy (the default suite stays under 15 min); .ci/run runs it
def test_a_schedule_gives_its_groups_as_blocks():
    """ScheduledProblem.blocks: per-group losses whose weighted sum is the objective, and
    per-group certificates whose conjunction is the certificate (from the same evaluation)."""
    from tuning.schedule import make_schedule

    cfg = _cfg(*SHORT, "experiment.distances_mm=[40.0, 80.0, 120.0, 160.0]")
    prob = make_schedule(cfg, 2)
    bl = prob.blocks()
    th = prob.theta0()
    assert bl.sizes == (flatten(th[prob.names[0]]).size,) * 2 and sum(bl.sizes) == flatten(th).size
    X = flatten(th)[None] + 0.3 * np.random.default_rng(1).standard_normal((4, flatten(th).size))
    f, ok, aux = batched_loss(prob.loss, prob.certified)(unflatten(X, th), prob.data())
    F, OK = bl.values(aux)
    assert F.shape == (4, 2) and OK.shape == (4, 2)
    np.testing.assert_allclose(F @ np.asarray(bl.weights), np.asarray(f), rtol=1e-12)
    assert np.array_equal(OK.all(axis=1), np.asarray(ok, bool))


@pytest.mark.slow  # heavy (the default suite stays under 15 min); .ci/run runs it
def test_each_block_restarts_on_its_own():
    """Four blocks of 2-D Rastrigin (global minimum 0 at the origin), every block started at
    (3, 3): without restarts a block stays in a local minimum; with each block restarting on
    its own (same population, new seeds), every block reaches the global minimum, and the
    search's best is the measured combination of the blocks' bests."""
    G = 4

    def parts(X):
        return np.stack([_rastrigin(X[:, 2 * b:2 * b + 2]) for b in range(G)], axis=1)

    f = lambda X: parts(X).mean(axis=1)                        # noqa: E731
    blocks = Blocks((2,) * G, (0.25,) * G, lambda aux: (aux, np.ones_like(aux, bool)))
    theta0 = {"x": np.full(2 * G, 3.0)}
    ends = {}
    for restarts in (0, 20):
        calls = []
        ends[restarts] = res = population_search(None, None, theta0, None, popsize=12, generations=3000, sigma0=2.0,
                                                 seed=4, evaluate=_numpy_evaluator(f, calls, parts), blocks=blocks,
                                                 restarts=restarts)
        assert set(calls) == {12}
        assert res.loss == pytest.approx(float(f(flatten(res.theta)[None])[0]), abs=1e-12)
    assert ends[0].restarts == 0 and ends[0].loss > 0.2         # blocks in local minima (>= 0.99 each, / 4)
    assert ends[20].restarts >= 1 and ends[20].loss < 1e-8
    assert np.max(np.abs(flatten(ends[20].theta))) < 1e-4


class _Clock:
    """A stand-in for ``time`` in tuning.population: each evaluator call advances it 1 s."""

    def __init__(self):
        self.now = 0.0

    def perf_counter(self):
        return self.now


def test_a_large_generation_is_cut_at_the_budget(monkeypatch):
    """Out of time inside a restart's generation of 8 pieces: what was evaluated is kept and
    counted, nothing else (evaluations = the evaluator's candidates, history consistent)."""
    import tuning.population as tp

    clock = _Clock()
    monkeypatch.setattr(tp, "time", clock)
    calls = []
    sphere = _numpy_evaluator(lambda X: np.sum(X**2, axis=-1), calls)

    def run(thetas, data):
        clock.now += 1.0
        return sphere(thetas, data)

    flat = lambda X: np.full(len(X), 1.0)   # noqa: E731  (flat: converged at once, so it restarts)
    res = population_search(None, None, {"x": np.ones(3)}, None, popsize=4, generations=10**6, sigma0=1.0, seed=0,
                            evaluate=lambda t, d: (flat(t["x"]), *run(t, d)[1:]), restarts=5, budget_s=38.5)
    assert res.evaluations == sum(calls) == res.history[-1]["evals"]
    assert [h["evals"] for h in res.history] == list(np.cumsum([h["lam"] for h in res.history]))
    # the first run converges after its window (34 generations of one piece, 34 s), the restart's
    # generations are 2 pieces (2 s): 36, 38 s, then the first piece of the next passes 38.5 s
    first = [h for h in res.history if h["run"] == 0]
    assert len(first) == 10 + math.ceil(30 * 3 / 4) + 1 and res.restarts == 1
    assert clock.now == 39.0
    assert res.history[-1]["lam"] == 4 and res.history[-2]["lam"] == 8   # the last generation was cut
    # the evaluation budget: generations * popsize, a restart's generation counting as several
    calls.clear()
    res = population_search(None, None, {"x": np.ones(3)}, None, popsize=4, generations=60, sigma0=1.0, seed=0,
                            evaluate=lambda t, d: (flat(t["x"]), *sphere(t, d)[1:]), restarts=5)
    assert res.evaluations == sum(calls) == 60 * 4 and res.restarts == 1


def test_restarts_and_blocks_are_deterministic_for_a_seed():
    G = 3

    def parts(X):
        return np.stack([_rastrigin(X[:, 2 * b:2 * b + 2]) for b in range(G)], axis=1)

    blocks = Blocks((2,) * G, (1 / 3,) * G, lambda aux: (aux, np.ones_like(aux, bool)))
    f = lambda X: parts(X).mean(axis=1)               # noqa: E731
    out = []
    for _ in range(2):
        for bl in (None, blocks):
            res = population_search(None, None, {"x": np.full(2 * G, 2.0)}, None, popsize=8, generations=300,
                                    sigma0=1.5, seed=9, evaluate=_numpy_evaluator(f, blocks_of_X=parts), blocks=bl,
                                    restarts=4)
            out.append([(h["evals"], h["best_loss"], h["gen_best_loss"]) for h in res.history])
    assert out[0] == out[2] and out[1] == out[3]


def test_a_block_counts_only_where_it_is_certified():
    """Block 1 is certified only where x_1[0] <= 0.5, its optimum at 1: the search's best must
    keep block 1 certified (at the boundary, where its value is 0.25 s_0) while the other
    blocks reach their optima; a search that ignored a block's certificate would return 0."""
    G, m = 3, 2
    c = np.ones((G, m))
    s = np.array([1.0, 10.0])

    def parts(X):
        return np.sum(s * (X.reshape(len(X), G, m) - c) ** 2, axis=-1)

    def values(X):
        ok = np.ones((len(X), G), bool)
        ok[:, 1] = X[:, m] <= 0.5
        return parts(X), ok

    def run(thetas, _data):
        X = np.asarray(thetas["x"], np.float64)
        F, OK = values(X)
        return F.mean(axis=1), OK.all(axis=1), X

    blocks = Blocks((m,) * G, (1 / 3,) * G, values)
    res = population_search(None, None, {"x": np.zeros(G * m)}, None, popsize=12, generations=400, sigma0=0.5,
                            seed=1, evaluate=run, blocks=blocks, restarts=3)
    x = flatten(res.theta)
    assert x[m] <= 0.5
    assert res.loss == pytest.approx(float(parts(x[None]).mean()), rel=1e-12)
    # the searches are told the values, not the certificates (as in the tuner, whose objective
    # penalises what is not certified): block 1's search goes to its uncertified optimum, and
    # its best certified sample lies near the boundary, never past the constrained optimum
    assert 0.25 * s[0] / G <= res.loss < 0.5 * s[0] / G
    np.testing.assert_allclose(x.reshape(G, m)[[0, 2]], c[[0, 2]], atol=1e-3)
