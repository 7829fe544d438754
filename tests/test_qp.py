"""The in-loop QP of eq. (26): exact on hostile instances (against brute-force enumeration),
the same at every batch size, the same in JAX, NumPy, the real-time controller and the C;
KKT conditions, gradients, the safeguard, and the real-time controller against the JAX loop."""

import concurrent.futures
import ctypes
import dataclasses
import functools
import json
import multiprocessing
import os
import subprocess
import sys

import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import qpsolvers
from hypothesis import given, settings
from jax.test_util import check_grads

import ngmpc_jax as ng
from ngmpc_jax import codegen, dual_qp, qp, qp_enum
from ngmpc_jax._soa import matvec
from ngmpc_jax.programs import mappings as _mappings
from ngmpc_jax.realtime import PIQP_SETTINGS, RealtimeController, simulate_plant_loop, valve_duties

from . import reference
from .conftest import PAPER, ROOT

HARD = json.loads((ROOT / "tests" / "data" / "qp_hard_cases.json").read_text())["cases"]
VIOLATION_TOL = 1e-9   # PWM counts (the acceptance)
GAP_TOL = 1e-9         # relative objective gap
POLES = jnp.array([0.1, 0.2, 0.3, 0.4])


@functools.lru_cache(maxsize=None)
def _plant():
    return ng.plant_from_config(ng.load_config(PAPER).plant)


def _static(N, m, du_min=None, du_max=None, Np=20):
    return ng.Static(Np=Np, N=N, n_constrained=m, du_min=du_min, du_max=du_max)


def _shape(static):
    """The static settings that fix the program: the rate limits' values only enter the bounds
    (computed in NumPy below), so every instance of one shape shares one compiled solver."""
    return ng.Static(Np=static.Np, N=static.N, n_constrained=static.n_constrained,
                     du_min=-1.0 if static.has_rate_limits else None, du_max=1.0 if static.has_rate_limits else None)


def _designs(static, alpha, R):
    n = len(alpha)
    params = ng.Params(k=jnp.zeros(n), e_max=jnp.full(n, 0.1), R=jnp.asarray(R, jnp.float64),
                       alpha=jnp.asarray(alpha, jnp.float64), poles=jnp.tile(POLES, (n, 1)))
    return _design_fn(_shape(static))(params)


@functools.lru_cache(maxsize=None)
def _design_fn(shape):
    plant = _plant()
    return jax.jit(jax.vmap(lambda p: ng.make_design(plant, p, shape)))


def _hostile_draw(rng, n, static):
    """alpha in [0, 0.99] (half of them below 0.05, where nearly parallel rows appear),
    R log-uniform in [1e-3, 10], states of scale 1 to 1e4 (log-uniform), u(k-1) anywhere."""
    alpha = np.where(rng.uniform(size=n) < 0.5, rng.uniform(0, 0.05, n), rng.uniform(0, 0.99, n))
    R = np.exp(rng.uniform(np.log(1e-3), np.log(10.0), n))
    scale = np.exp(rng.uniform(0.0, np.log(1e4), n))
    xs = rng.normal(0, 1, (n, 4)) * scale[:, None]
    u_prev = rng.uniform(static.u_min, static.u_max, n)
    return alpha, R, xs, u_prev


def _hostile(rng, n, static):
    alpha, R, xs, u_prev = _hostile_draw(rng, n, static)
    return _designs(static, alpha, R), xs, u_prev


@functools.lru_cache(maxsize=None)
def _solver(shape, dtype="float64"):
    max_iter = qp.default_iterations(shape)

    def one(qd, x, l, h):
        # the loop's written-out products (a batched matmul's summation order depends on the batch size)
        z, s = qp.solve(qd, -jnp.stack(matvec(qd.Kz, tuple(x))), l, h, max_iter)
        return jnp.stack(matvec(qd.T, tuple(z))), z, s.status, s.it

    return jax.jit(jax.vmap(one))


def _bounds(static, u_prev):
    rows = [dual_qp.row_bounds(static.n_constrained, u, static.u_min, static.u_max, static.du_min, static.du_max)
            for u in np.atleast_1d(u_prev)]
    return np.array([r[0] for r in rows]), np.array([r[1] for r in rows])


def _solve(static, d, xs, u_prev, dtype="float64"):
    dt = jnp.dtype(dtype)
    qd = jax.tree.map(lambda a: a.astype(dt), d.qp)
    l, h = _bounds(static, u_prev)
    out = _solver(_shape(static), dtype)(qd, jnp.asarray(xs, dt), jnp.asarray(l, dt), jnp.asarray(h, dt))
    return [np.asarray(a) for a in out] + [l, h]


def _violation(G, eta, l, h):
    g = G @ eta
    with np.errstate(invalid="ignore"):
        return float(max(np.max(np.where(np.isfinite(h), g - h, 0.0)), np.max(np.where(np.isfinite(l), l - g, 0.0)),
                         0.0))


def _cost(Om, q, x):
    return 0.5 * x @ Om @ x + q @ x


def _gap(Om, q, G, l, h, eta, f_ref):
    """The relative objective gap of ``eta`` against the exact optimum. The float64 enumeration
    screens; where it sees a gap above a tenth of the tolerance, the exact rational arithmetic of
    reference.exact_qp decides (float64's own round-off and its 1e-9 feasibility slack reach 1e-9
    relative on near-parallel rows, on the reference's side as often as on the solver's)."""
    gap = (_cost(Om, q, eta) - f_ref) / max(1.0, abs(f_ref))
    if gap <= GAP_TOL / 10:
        return gap
    f_exact = reference.exact_qp(Om, q, G, l, h)
    return float((reference.exact_cost(Om, q, eta) - f_exact) / max(1, abs(f_exact)))


def _check(static, d, xs, u_prev, eta, status, l, h, idx=None):
    """Violation and objective gap of every instance against the brute-force enumeration."""
    bad = []
    for i in range(len(xs)) if idx is None else idx:
        Om, Psi, G = (np.asarray(a[i]) for a in (d.Omega, d.Psi, d.qp.G))
        q = Psi @ xs[i]
        x_ref, f_ref = reference.enumerate_qp(Om, q, G, l[i], h[i])
        v = _violation(G, eta[i], l[i], h[i])
        gap = _gap(Om, q, G, l[i], h[i], eta[i], f_ref)
        if v > VIOLATION_TOL or gap > GAP_TOL or status[i] != 1:
            bad.append((i, v, gap, int(status[i])))
    return bad


# Shapes where enumeration stays cheap (C(P, N) 2^N below about 10^4). Four run in the default suite
# (rate limits, m = 1 and 2, the paper's N = 3); the longer horizons and N = 4, 5 (12-19 s each) in the
# slow pass, to keep the default suite under 15 minutes on a clean clone.
_slow = pytest.mark.slow
SHAPES = [(3, 7, None), pytest.param(3, 20, None, marks=_slow), (3, 8, (-40.0, 60.0)),
          pytest.param(2, 20, (-25.0, 90.0), marks=_slow), pytest.param(4, 6, None, marks=_slow),
          pytest.param(5, 7, None, marks=_slow), (3, 1, None), (2, 2, (-10.0, 10.0)), (3, 3, None),
          pytest.param(4, 3, None, marks=_slow), pytest.param(2, 3, None, marks=_slow)]


@pytest.mark.parametrize("N,m,rates", SHAPES)
def test_exact_on_hostile_instances_against_enumeration(N, m, rates):
    static = _static(N, m, *(rates or (None, None)))
    rng = np.random.default_rng(1000 * N + m)
    d, xs, u_prev = _hostile(rng, 150, static)
    eta, _, status, _, l, h = _solve(static, d, xs, u_prev)
    bad = _check(static, d, xs, u_prev, eta, status, l, h)
    assert not bad, f"{len(bad)} of 150 instances off (index, violation, gap, status): {bad[:5]}"


# Two of the 10^5 acceptance instances on which the float64 enumeration itself is off by more
# than 1e-9 relative (it accepts vertices infeasible by up to 1e-9, and rounds): the solver is
# within 1e-9 of the exact optimum on each, as rational arithmetic shows.
REFEREE_CASES = [  # (N, m, du, alpha, R, u_prev, xs, float64 gap seen in the batched run)
    (3, 5, (-25.55266886136602, 56.38429018158691), 0.005977174081536307, 1.1120997444404677, -254.96080852799207,
     [-13.71009687698363, -65.58486291098787, -12.579384685629801, 15.620124770415039], 1.73e-9),
    (3, 14, (None, None), 0.03898346769336777, 0.007109479654851077, 254.6948860892877,
     [561.1479139218271, 10289.305576631448, 4237.141567762995, -8962.302163507546], 1.55e-9),
]


def test_exact_reference_on_a_qp_solved_by_hand():
    """min 1/2 |x|^2 - 2 x1 - 2 x2 s.t. x1 + x2 <= 1, -1 <= x1 - x2 <= 1: x = (1/2, 1/2), cost -7/4."""
    from fractions import Fraction
    Om, q = np.eye(2), np.array([-2.0, -2.0])
    G, l, h = np.array([[1.0, 1.0], [1.0, -1.0]]), np.array([-np.inf, -1.0]), np.array([1.0, 1.0])
    assert reference.exact_qp(Om, q, G, l, h) == Fraction(-7, 4)
    assert reference.exact_cost(Om, q, np.array([0.5, 0.5])) == Fraction(-7, 4)


@pytest.mark.parametrize("case", REFEREE_CASES, ids=lambda c: f"N{c[0]}-m{c[1]}")
def test_the_float64_reference_is_refereed_exactly(case):
    """The float64 enumeration sees a gap above 1e-9 here; the exact optimum shows none."""
    N, m, du, alpha, R, u_prev, xs, seen = case
    static = _static(N, m, *du)
    d = _designs(static, [alpha], [R])
    eta, _, status, _, l, h = _solve(static, d, np.array([xs]), np.array([u_prev]))
    Om, Psi, G = (np.asarray(a[0]) for a in (d.Omega, d.Psi, d.qp.G))
    q = Psi @ np.asarray(xs)
    f64 = reference.enumerate_qp(Om, q, G, l[0], h[0])[1]
    f_exact = reference.exact_qp(Om, q, G, l[0], h[0])
    # the float64 enumeration's optimum is itself below the exact one (a vertex infeasible within its slack)
    assert float((f_exact - f64) / max(1, abs(f_exact))) > GAP_TOL
    assert status[0] == 1 and _violation(G, eta[0], l[0], h[0]) <= VIOLATION_TOL
    assert _gap(Om, q, G, l[0], h[0], eta[0], f64) <= GAP_TOL


def _hard(case):
    static = _static(case["N"], case["m"], case["du_min"], case["du_max"])
    d = _designs(static, [case["alpha"]], [case["R"]])
    return static, d, np.asarray([case["xs"]]), np.asarray([case["u_prev"]])


@pytest.mark.parametrize("which", ["three shapes", pytest.param("all", marks=pytest.mark.slow)])
def test_the_cases_the_primal_solver_got_wrong(which):
    """Each of these violated a bound by more than 1e-9 (up to ~1e5 counts before the clip); the
    NumPy specification of the algorithm (ngmpc_jax.dual_qp) lands on the same point. The default
    suite takes three shapes: that of the case on record (N 3, m 6, no rate limits) and the first
    two, in the file's order, of those with the most cases; CI's slow run takes all."""
    groups = {}
    for case in HARD:
        groups.setdefault((case["N"], case["m"], case["du_min"] is not None), []).append(case)
    if which != "all":
        keep = sorted(groups, key=lambda g: (g != (3, 6, False), -len(groups[g])))[:3]
        groups = {g: groups[g] for g in keep}
    for (N, m, rates), cases in groups.items():
        shape = _shape(_static(N, m, -1.0 if rates else None, 1.0 if rates else None))
        d = _designs(shape, [c["alpha"] for c in cases], [c["R"] for c in cases])
        xs = np.array([c["xs"] for c in cases])
        u_prev = np.array([c["u_prev"] for c in cases])
        rows = [dual_qp.row_bounds(m, c["u_prev"], -255.0, 255.0, c["du_min"], c["du_max"]) for c in cases]
        l, h = np.array([r[0] for r in rows]), np.array([r[1] for r in rows])
        out = _solver(shape)(d.qp, jnp.asarray(xs), jnp.asarray(l), jnp.asarray(h))
        eta, z, status = (np.asarray(a) for a in out[:3])
        bad = _check(shape, d, xs, u_prev, eta, status, l, h)
        assert not bad, [(cases[b[0]]["name"], b[1:]) for b in bad]
        for i, c in enumerate(cases):
            facts = dual_qp.prepare(*(np.asarray(a[i]) for a in (d.Omega, d.Psi, d.qp.G, d.L0)))
            z_np, _, _, done, _ = dual_qp.solve(facts, -facts["Kz"] @ xs[i], l[i], h[i], qp.default_iterations(shape))
            assert done, c["name"]
            np.testing.assert_allclose(z_np, z[i], rtol=0, atol=1e-10 * (1 + np.abs(z[i]).max()), err_msg=c["name"])


def _rt_du(static, d, x, u_prev, solver):
    """The real-time controller's du at state ``x`` (one step from a set observer state)."""
    gains = {k: np.asarray(getattr(d, k)[0]) for k in ("A", "B", "L0", "Omega", "Psi", "K_obs", "M", "Mdu")}
    ctl = RealtimeController(gains, k=0.0, e_max=0.1, u_min=static.u_min, u_max=static.u_max, du_min=static.du_min,
                             du_max=static.du_max, solver=solver)
    ctl.xhat = np.asarray(x, np.float64).copy()
    ctl.u_prev = float(u_prev)
    r = 0.0  # k = 0: xs = [dxhat; yhat - r] = x with r = 0
    u = ctl.step(float(x[-1]) + 0.0, r)  # y = yhat: no innovation needed, du does not depend on y
    return u - float(u_prev), ctl


class _CQP:
    """The generated C's QP (ngmpc_controller.c with -DNGMPC_EXPOSE_QP) for one design."""

    def __init__(self, folder, static, d):
        i = 0
        doc = {"sha256": "test", "sample_time_s": 0.01,
               "augmented": {"A": np.asarray(d.A[i]).tolist(), "B": np.asarray(d.B[i]).reshape(-1).tolist()},
               "observer": {"K_obs": np.asarray(d.K_obs[i]).tolist()},
               "laguerre": {"N": static.N},
               "nonlinear_gain": {"k": 0.0, "e_max": 0.1},
               "safety": {"y_min_mm": -200.0, "y_max_mm": 400.0, "r_min_mm": 0.0, "r_max_mm": 200.0},
               "mpc": {"n_constrained": static.n_constrained, "u_min": static.u_min, "u_max": static.u_max,
                       "du_min": static.du_min, "du_max": static.du_max, "K_mpc": np.asarray(d.K_mpc[i]).tolist(),
                       "qp": {"G": np.asarray(d.qp.G[i]).tolist(), "Kz": np.asarray(d.qp.Kz[i]).tolist(),
                              "Ghat": np.asarray(d.qp.Ghat[i]).tolist(), "nu": np.asarray(d.qp.nu[i]).tolist(),
                              "c": np.asarray(d.qp.c[i]).tolist(), "max_iterations": qp.default_iterations(static),
                              "tol_factor": dual_qp.TOL_FACTOR, "dep_factor": dual_qp.DEP_FACTOR}}}
        for name, text in codegen.c_files(doc).items():
            (folder / name).write_text(text)
        lib = folder / "libqp.so"
        subprocess.run(["gcc", "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic", "-DNGMPC_EXPOSE_QP",
                        "-fPIC", "-shared", "ngmpc_controller.c", "-o", str(lib), "-lm"], cwd=folder, check=True,
                       capture_output=True)
        self.lib = ctypes.CDLL(str(lib))
        self.N, self.P = static.N, qp.n_rows(static)

    def solve(self, z_u, l, h):
        D = ctypes.c_double
        z = (D * self.N)()
        it = ctypes.c_int()
        status = self.lib.ngmpc_qp_solve((D * self.N)(*z_u), (D * self.P)(*l), (D * self.P)(*h), z, ctypes.byref(it))
        return np.array(z[:]), status, it.value

    def close(self):
        import _ctypes
        _ctypes.dlclose(self.lib._handle)
        self.lib = None


@pytest.mark.slow  # 20-32 s: in the slow pass, to keep the default suite under 15 minutes
def test_jax_numpy_realtime_and_c_agree_on_the_hard_cases(tmp_path):
    for j, case in enumerate(HARD[::7]):
        static, d, xs, u_prev = _hard(case)
        eta, z, status, _, l, h = _solve(static, d, xs, u_prev)
        du_jax = float(np.asarray(d.L0[0]) @ eta[0])
        lo = max(static.u_min - u_prev[0], -np.inf if static.du_min is None else static.du_min)
        hi = min(static.u_max - u_prev[0], np.inf if static.du_max is None else static.du_max)
        du_jax = min(max(du_jax, lo), hi)
        folder = tmp_path / f"c{j}"
        folder.mkdir()
        zc, st_c, _ = _CQP(folder, static, d).solve(-(np.asarray(d.qp.Kz[0]) @ xs[0]), l[0], h[0])
        assert st_c == 1
        np.testing.assert_allclose(zc, z[0], rtol=0, atol=1e-9 * (1 + np.abs(z[0]).max()))
        for solver in ("piqp", "dual"):
            du_rt, _ = _rt_du(static, d, xs[0], u_prev[0], solver)
            assert abs(du_rt - du_jax) <= 1e-9 * (1 + abs(du_jax)), (case["name"], solver, du_rt, du_jax)


def _np_mv(M, x):
    """Batched ``M @ x`` as NumPy multiply-adds, one column at a time: elementwise, so each
    instance's rounding does not depend on the batch around it."""
    acc = M[..., 0] * x[:, None, 0]
    for k in range(1, x.shape[1]):
        acc = acc + M[..., k] * x[:, None, k]
    return acc


def _solve_batch(static, d, xs, u_prev, idx):
    """``qp.solve_batch`` on the instances ``idx``: the library's batched entry, with the loop's
    products before and after it done in NumPy."""
    pick = lambda a: np.asarray(a)[idx]  # noqa: E731
    qd = jax.tree.map(pick, d.qp)
    l, h = _bounds(static, np.asarray(u_prev)[idx])
    z, s = qp.solve_batch(qd, -_np_mv(qd.Kz, np.asarray(xs)[idx]), l, h, qp.default_iterations(_shape(static)))
    z = np.asarray(z)
    return _np_mv(qd.T, z), np.asarray(s.status), np.asarray(s.it)


@pytest.mark.parametrize("stride", [40, pytest.param(5, marks=pytest.mark.slow)])
def test_the_same_answer_at_every_batch_size(stride):
    """Bit for bit at batch sizes 1, 8, 64 and 2005 through ``qp.solve_batch``: the solver's
    arithmetic is written out so that XLA cannot reorder it by batch size, and the batch is
    solved in padded chunks of ``qp.CHUNK`` through one compiled program (XLA's fusion depends
    on the array sizes, and LLVM then contracts other multiply-adds into FMAs; see docs/qp.md)."""
    static = _static(3, 9, -50.0, 70.0)
    d, xs, u_prev = _hostile(np.random.default_rng(5), 2005, static)
    full, status, it = _solve_batch(static, d, xs, u_prev, np.arange(2005))
    assert (status == 1).all()
    for n in (8, 64):
        assert np.array_equal(_solve_batch(static, d, xs, u_prev, np.arange(n))[0], full[:n]), n
    for i in list(range(0, 2005, stride)) + [2004]:  # every 40th alone (default suite), every 5th (slow)
        one, s1, it1 = _solve_batch(static, d, xs, u_prev, np.array([i]))
        assert s1[0] == status[i] and it1[0] == it[i], i
        assert np.array_equal(one[0], full[i]), (i, one[0], full[i])
    # the same instances in another order and in another batch: the same bits
    perm = np.random.default_rng(6).permutation(2005)[:123]
    assert np.array_equal(_solve_batch(static, d, xs, u_prev, perm)[0], full[perm])
    # an empty batch: empty answers of the right shapes
    qd0 = jax.tree.map(lambda a: np.asarray(a)[:0], d.qp)
    P = qd0.nu.shape[1]
    z0, s0 = qp.solve_batch(qd0, np.zeros((0, 3)), np.zeros((0, P)), np.zeros((0, P)), 10)
    assert z0.shape == (0, 3) and s0.status.shape == (0,) and s0.slots.shape == (0, 3)


@pytest.mark.parametrize("N, m, rates", [(3, 3, None), (2, 3, None), (4, 3, None), (3, 2, None), (2, 2, (-10.0, 10.0)),
                                          (3, 2, (-30.0, 40.0)), (1, 3, None), (1, 15, None)])
def test_the_enumerated_active_set_is_the_searchs(N, m, rates):
    """Where the rollout enumerates the active sets (``qp.enumerates``: 27 or fewer), it finds one
    on hostile instances (a quarter with u(k-1) at a limit, so rows through the origin; alpha
    below 0.05 for half, so nearly parallel rows) and its polished optimum is the search's to
    1e-9 of the instance's scale; with every subset marked unusable, the fallback search gives
    the search's active set and status exactly."""
    static = _static(N, m, *(rates or (None, None)))
    assert qp_enum.enumerates(qp.n_rows(static), N, static)
    assert not qp_enum.enumerates(qp.n_rows(static), N, dataclasses.replace(static, qp_iterations=5))
    rng = np.random.default_rng(10 * N + m)
    d, xs, u_prev = _hostile(rng, 600, static)
    u_prev[::4] = static.u_max
    u_prev[1::8] = static.u_min
    l, h = _bounds(static, u_prev)
    z_u = jnp.asarray(-_np_mv(d.qp.Kz, xs))
    it = qp.default_iterations(static)

    def both(qd, z, l, h):
        sl, found = qp_enum.enumerate_active_set(qd, z, l, h)
        s = qp._search(qd, z, l, h, it)
        fb, fst = qp._active_slots(qd._replace(enum=qd.enum._replace(ok=tuple(
            None if o is None else jnp.zeros_like(o) for o in qd.enum.ok))), z, l, h, it)
        return found, qp._polish(qd, z, l, h, sl), qp._polish(qd, z, l, h, s.slots), s.slots, s.status, fb, fst

    found, z_e, z_s, s_slots, s_status, fb, fst = (np.asarray(a) for a in jax.jit(jax.vmap(both))(
        d.qp, z_u, jnp.asarray(l), jnp.asarray(h)))
    assert (s_status == 1).all()
    assert found.mean() >= 0.99, found.mean()
    scale = 1.0 + np.max(np.abs(np.asarray(z_u)), axis=1)
    err = np.max(np.abs(z_e - z_s), axis=1) / scale
    assert np.max(err[found]) < 1e-9, (np.max(err[found]), np.argmax(np.where(found, err, 0)))
    assert np.array_equal(fb, s_slots) and np.array_equal(fst, s_status)
    # float32: the enumerated set's polished z fails the search's own final test (v <= tau) no more
    # often than the search's (float32's polish fails it at a few instances either way; at N = 1 the
    # first set that passed, not the least violating, failed it at 8 and 25 of 600 against 0)
    qd32 = jax.tree.map(lambda a: a.astype(jnp.float32), d.qp)
    a32 = (qd32, z_u.astype(jnp.float32), jnp.asarray(l, jnp.float32), jnp.asarray(h, jnp.float32))

    def excess(qd, z, l, h):
        zs = (qp._polish(qd, z, l, h, qp_enum.enumerate_active_set(qd, z, l, h)[0]),
              qp._polish(qd, z, l, h, qp._search(qd, z, l, h, it).slots))
        cons = qp._constraints(qd, l, h)
        return [jnp.max(jnp.where(cons.valid, v - tau, -jnp.inf))
                for _, v, tau in (qp._violations(qd, cons, x, z) for x in zs)]

    ex_e, ex_s = (np.asarray(a) > 0 for a in jax.jit(jax.vmap(excess))(*a32))
    assert np.sum(ex_e) <= np.sum(ex_s), (np.sum(ex_e), np.sum(ex_s), np.nonzero(ex_e & ~ex_s)[0][:5])
    # against the independent brute force, through the rollout's path (qp.solve polishes the enumerated
    # set), on the instances with u(k-1) inside its limits: at a limit the optimum is the origin, z is
    # round-off (1e-12 at states of 1e4) and the cost's gap relative to 1 reaches 1e-7 for the search too
    eta, _, status, _, l2, h2 = _solve(static, d, xs, u_prev)
    inside = np.nonzero(np.abs(u_prev) < static.u_max)[0]
    bad = _check(static, d, xs, u_prev, eta, status, l2, h2, idx=inside)
    assert not bad, f"{len(bad)} of {len(inside)} instances off (index, violation, gap, status): {bad[:5]}"


@pytest.mark.parametrize("N, m, rates", [(3, 5, False), (3, 9, True), (2, 20, True)])
def test_the_feasibility_shortcut_is_the_searchs_first_test(N, m, rates):
    """The loop skips the search where ``qp._feasible`` says the unconstrained optimum is
    feasible. On hostile instances, a quarter with ``u(k-1)`` at a limit (rows through the
    origin) and some with non-finite states, it must say so exactly where the NumPy reference
    stops before its first iteration."""
    static = _static(N, m, *((-40.0, 60.0) if rates else (None, None)))
    rng = np.random.default_rng(100 * N + m)
    d, xs, u_prev = _hostile(rng, 400, static)
    u_prev[::4] = static.u_max
    u_prev[1::8] = static.u_min
    xs[3::50, 1] = np.nan
    xs[5::50, 0] = np.inf
    l, h = _bounds(static, u_prev)
    z_u = -_np_mv(d.qp.Kz, xs)
    got = np.asarray(jax.jit(jax.vmap(qp._feasible))(d.qp, jnp.asarray(z_u), jnp.asarray(l), jnp.asarray(h)))
    want = np.empty(len(xs), bool)
    for i in range(len(xs)):
        facts = {k: np.asarray(getattr(d.qp, k)[i]) for k in ("Ghat", "nu")}
        with np.errstate(invalid="ignore"):
            _, _, _, done, it = dual_qp.solve(facts, z_u[i], l[i], h[i], 0)
        want[i] = done and it == 0
    assert 0.2 < want.mean() < 0.9, want.mean()   # both kinds are exercised
    assert np.array_equal(got, want), np.nonzero(got != want)[0][:10]


# ------------------------------------------------------------------------------------------
# The acceptance run: 10^5 hostile instances (slow; CI runs it)
# ------------------------------------------------------------------------------------------

def _reference_row(args):
    """Worker (NumPy only): the exact optimum's cost, by full enumeration where it is cheap, else by
    enumeration over the rows piqp finds near-active, proven optimal by its feasibility on every row."""
    Om, q, G, l, h, N = args
    P = G.shape[0]
    from math import comb
    if sum(comb(P, k) * 2**k for k in range(1, N + 1)) <= 20000:
        return reference.enumerate_qp(Om, q, G, l, h)[1], "full"
    fh, fl = np.isfinite(h), np.isfinite(l)
    sol = qpsolvers.solve_qp(Om, q, np.vstack([G[fh], -G[fl]]), np.r_[h[fh], -l[fl]], solver="piqp", **PIQP_SETTINGS)
    if sol is None:   # piqp gave no answer: the exact enumeration over every row decides
        return reference.enumerate_qp(Om, q, G, l, h)[1], "full"
    g = G @ sol
    near = (g >= h - 1e-5 * (1 + np.abs(h))) | (g <= l + 1e-5 * (1 + np.abs(l)))
    x, f = reference.enumerate_qp(Om, q, G[near], l[near], h[near])
    if x is None or _violation(G, x, l, h) > 1e-9:
        return reference.enumerate_qp(Om, q, G, l, h)[1], "full"
    return f, "restricted"


def _free_programs():
    _solver.cache_clear()
    _design_fn.cache_clear()
    jax.clear_caches()


@pytest.mark.slow
def test_acceptance_1e5_hostile_instances():
    """10^5 instances: alpha in [0, 0.99], R in [1e-3, 10], m from 1 to Np = 20, scale 1 to 1e4,
    with and without rate limits, N in {2, 3}: no violation above 1e-9 counts and no objective gap
    above 1e-9 (relative) against brute-force enumeration; the search never hits its limit."""
    rng = np.random.default_rng(20261215)
    total, rows, worst_v, worst_gap, max_it, kinds = 0, [], 0.0, -np.inf, 0, {"full": 0, "restricted": 0}
    peak_maps = 0
    shapes = [(N, m, r) for N in (2, 3) for m in range(1, 21) for r in (False, True)]
    per = 100_000 // len(shapes)
    ctx = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(2, mp_context=ctx) as pool:
        for N, m, rates in shapes:
            du = (-float(rng.uniform(1, 100)), float(rng.uniform(1, 100))) if rates else (None, None)
            static = _static(N, m, *du)
            d, xs, u_prev = _hostile(rng, per, static)
            eta, _, status, it, l, h = _solve(static, d, xs, u_prev)
            peak_maps = max(peak_maps, _mappings())
            _free_programs()   # 80 shapes' programs kept mapped would reach vm.max_map_count (ngmpc_jax/programs.py)
            assert np.all(status == 1), (N, m, rates)
            max_it = max(max_it, int(it.max()))
            Om, Psi, G = (np.asarray(a) for a in (d.Omega, d.Psi, d.qp.G))
            q = np.einsum("bij,bj->bi", Psi, xs)
            for i, (f_ref, kind) in enumerate(pool.map(_reference_row, [(Om[i], q[i], G[i], l[i], h[i], N)
                                                                         for i in range(per)], chunksize=64)):
                kinds[kind] += 1
                v = _violation(G[i], eta[i], l[i], h[i])
                gap = _gap(Om[i], q[i], G[i], l[i], h[i], eta[i], f_ref)
                worst_v, worst_gap = max(worst_v, v), max(worst_gap, gap)
                if v > VIOLATION_TOL or gap > GAP_TOL:
                    rows.append((N, m, rates, i, v, gap))
            total += per
    print(f"\n{total} instances ({kinds['full']} fully enumerated, {kinds['restricted']} over piqp's near-active rows, "
          f"proven feasible): worst violation {worst_v:.3g} counts, worst relative gap {worst_gap:.3g}, "
          f"most iterations {max_it}, at most {peak_maps} memory mappings")
    assert total >= 99_000
    assert peak_maps < 30_000, peak_maps   # far below vm.max_map_count (65530): the programs are freed
    assert not rows, f"{len(rows)} instances off: {rows[:5]}"


@pytest.mark.slow
def test_c_on_random_hostile_instances(tmp_path):
    """200 random hostile instances (one design each, so one C build each) in the generated C,
    against the JAX solver. The instances are drawn first and solved batched per shape (a few
    compiled programs: solved one by one, the hundreds of programs compiled after the 10^5
    acceptance ended in a segmentation fault inside XLA's compiler)."""
    _free_programs()
    rng = np.random.default_rng(77)
    drawn = []
    for _ in range(200):
        N, m = int(rng.integers(2, 4)), int(rng.integers(2, 21))
        du = (-float(rng.uniform(1, 100)), float(rng.uniform(1, 100))) if rng.uniform() < 0.5 else (None, None)
        static = _static(N, m, *du)
        drawn.append((static,) + tuple(a[0] for a in _hostile_draw(rng, 1, static)))
    groups = {}
    for j, (static, alpha, R, xs, u_prev) in enumerate(drawn):
        groups.setdefault(_shape(static), []).append(j)
    peak_maps = 0
    for idx in groups.values():
        d = _designs(drawn[idx[0]][0], [drawn[j][1] for j in idx], [drawn[j][2] for j in idx])
        xs = np.array([drawn[j][3] for j in idx])
        rows = [dual_qp.row_bounds(drawn[j][0].n_constrained, drawn[j][4], drawn[j][0].u_min, drawn[j][0].u_max,
                                   drawn[j][0].du_min, drawn[j][0].du_max) for j in idx]
        l, h = np.array([r[0] for r in rows]), np.array([r[1] for r in rows])
        qd = d.qp
        out = _solver(_shape(drawn[idx[0]][0]))(qd, jnp.asarray(xs), jnp.asarray(l), jnp.asarray(h))
        z, status = np.asarray(out[1]), np.asarray(out[2])
        for i, j in enumerate(idx):
            one = jax.tree.map(lambda a: a[i:i + 1], d)
            folder = tmp_path / f"c{j}"
            folder.mkdir()
            cqp = _CQP(folder, drawn[j][0], one)
            zc, st_c, _ = cqp.solve(-(np.asarray(one.qp.Kz[0]) @ xs[i]), l[i], h[i])
            cqp.close()
            assert st_c == 1 and status[i] == 1
            np.testing.assert_allclose(zc, z[i], rtol=0, atol=1e-9 * (1 + np.abs(z[i]).max()), err_msg=str(j))
        peak_maps = max(peak_maps, _mappings())
        _free_programs()   # every shape's programs kept: 56 000 mappings by the last (ngmpc_jax/programs.py)
    leaked = []
    if os.path.exists("/proc/self/maps"):   # every C build was unloaded again
        with open("/proc/self/maps") as f:
            leaked = [line for line in f if str(tmp_path) in line]
    print(f"\n{len(drawn)} instances in {len(groups)} shapes: at most {peak_maps} memory mappings")
    assert not leaked, leaked[:3]
    assert peak_maps < 30_000, peak_maps   # far below vm.max_map_count (65530): the programs are freed


# ------------------------------------------------------------------------------------------
# KKT conditions (property test), float32, gradients, the safeguard
# ------------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=None)
def _jitted_instance(m: int, rates: bool):
    static = ng.Static(Np=20, N=3, n_constrained=m, du_min=-30.0 if rates else None, du_max=45.0 if rates else None)

    @jax.jit
    def solve(plant, alpha, R, xs, u_prev):
        p = ng.Params(k=0.0, e_max=0.1, R=R, alpha=alpha, poles=POLES)
        d = ng.make_design(plant, p, static)
        l, h = qp.row_bounds(static, u_prev, jnp.float64)
        z, s = qp.solve(d.qp, -d.qp.Kz @ xs, l, h, qp.default_iterations(static))
        return d.qp.T @ z, s, d, l, h

    return solve


@pytest.mark.slow  # 44 s (eight compiled shapes); the case on record below stays in the default suite
@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), m=st.sampled_from([2, 4, 7, 12]), rates=st.booleans(), scale=st.floats(1.0, 1e4),
       small_alpha=st.booleans())
def test_kkt_conditions_and_feasibility(seed, m, rates, scale, small_alpha):
    rng = np.random.default_rng(seed)
    xs = rng.normal(0, scale, 4)
    alpha = rng.uniform(0.0, 0.05) if small_alpha else rng.uniform(0.0, 0.99)
    eta, s, d0, l, h = _jitted_instance(m, rates)(_plant(), alpha, np.exp(rng.uniform(np.log(1e-3), np.log(10.0))),
                                                 jnp.asarray(xs), rng.uniform(-255, 255))
    _assert_kkt(np.asarray(eta), s, d0, np.asarray(l), np.asarray(h), xs)


def _assert_kkt(eta, s, d0, l, h, xs):
    G, Om, f = np.asarray(d0.qp.G), np.asarray(d0.Omega), np.asarray(d0.Psi) @ xs
    assert int(s.status) == 1
    assert _violation(G, eta, l, h) <= VIOLATION_TOL
    # stationarity with the search's multipliers, mapped back from the normalised constraints
    P = G.shape[0]
    lam = np.zeros(P)
    for slot, u in zip(np.asarray(s.slots), np.asarray(s.u)):
        if slot >= 0:
            row, sign = (slot, 1.0) if slot < P else (slot - P, -1.0)
            lam[row] += sign * u / float(np.asarray(d0.qp.nu)[row])
    assert np.all(np.asarray(s.u)[np.asarray(s.slots) >= 0] >= -1e-9 * (1 + np.abs(np.asarray(s.u)).max()))
    np.testing.assert_allclose(Om @ eta + f + G.T @ lam, 0.0, atol=1e-7 * (1 + np.abs(f).max()))


def test_kkt_on_the_case_on_record():
    """Hypothesis seed 1375, m 6, no rate limits, scale 139: the old solver ended on {0, 1, 3}."""
    case = HARD[0]
    rng = np.random.default_rng(1375)
    xs = rng.normal(0, 139.0, 4)
    np.testing.assert_allclose(xs, case["xs"])
    eta, s, d0, l, h = _jitted_instance(6, False)(_plant(), case["alpha"], case["R"], jnp.asarray(xs), case["u_prev"])
    _assert_kkt(np.asarray(eta), s, d0, np.asarray(l), np.asarray(h), xs)


@pytest.mark.parametrize("rates,N", [(False, 3), (True, 3), (False, 1)])
def test_float32_accuracy_of_the_solver(rates, N):
    """float32 solves (the Monte Carlo's controller dtype) against float64, on the paper-like range
    (alpha in [0, 0.9), R in [0.01, 10], states of scale 300), as documented in docs/qp.md. At
    N = 1 every row is parallel, and several active sets pass the enumeration within its tolerance."""
    static = ng.Static(Np=20, N=N, n_constrained=5 if rates else 3,
                       du_min=-60.0 if rates else None, du_max=80.0 if rates else None)
    rng = np.random.default_rng(7)
    n = 5000
    d = _designs(static, rng.uniform(0.0, 0.9, n), np.exp(rng.uniform(np.log(0.01), np.log(10.0), n)))
    xs = np.c_[rng.normal(0, 300, (n, 3)), rng.normal(0, 30, (n, 1))]
    u_prev = rng.uniform(static.u_min, static.u_max, n)
    e64, _, s64, _, l, h = _solve(static, d, xs, u_prev)
    e32, _, s32, _, _, _ = _solve(static, d, xs, u_prev, "float32")
    e32 = e32.astype(np.float64)
    assert np.all(np.isfinite(e32)) and np.all(s64 == 1)
    assert np.mean(s32 == 1) >= 0.999
    rel = np.max(np.abs(e32 - e64), axis=1) / (1.0 + np.max(np.abs(e64), axis=1))
    assert np.quantile(rel, 0.99) < 1e-5
    assert np.mean(rel > 1e-3) <= 0.001
    G = np.asarray(d.qp.G)
    viol = np.array([_violation(G[i], e32[i], l[i], h[i]) for i in range(n)])
    assert np.quantile(viol, 0.999) < 0.1   # counts


def test_gradients_through_the_qp_at_active_constraints():
    plant = _plant()
    static = ng.Static(Np=20, N=3, n_constrained=3)
    xs = jnp.array([120.0, 80.0, 40.0, -60.0])

    def du(R, alpha, u_prev, x0):
        p = ng.Params(k=0.0, e_max=0.1, R=R, alpha=alpha, poles=POLES)
        d = ng.make_design(plant, p, static)
        return qp.constrained_du(d, static, (x0, xs[1], xs[2], xs[3]), u_prev)[0]

    du = jax.jit(du)
    args = (0.1, 0.1, 100.0, 120.0)
    # the instance has an active constraint that is not the first sample's (a genuine QP)
    d = ng.make_design(plant, ng.Params(0.0, 0.1, 0.1, 0.1, POLES), static)
    l, h = qp.row_bounds(static, 100.0, jnp.float64)
    _, s = qp.solve(d.qp, -d.qp.Kz @ xs, l, h, 20)
    assert np.any(np.asarray(s.slots) >= 0)
    check_grads(du, args, order=1, modes=("fwd", "rev"), eps=1e-4, atol=1e-6, rtol=1e-5)


@pytest.mark.slow  # 31 s; the QP's own gradients at active constraints (above) stay in the default suite
def test_rollout_gradient_with_qp_matches_finite_differences(paper_cfg, paper_design):
    plant = paper_design[0]
    static = ng.Static(Np=20, N=3, n_constrained=3)
    base = ng.params_from_config(paper_cfg)

    def loss(k, R):
        res = ng.rollout(ng.LoopSpec("ng-cmpc", static, 120, 0.01), base._replace(k=k, R=R), jnp.asarray([80.0]), plant)
        return jnp.mean(res.smooth.itae + res.smooth.soft_settling_s)

    g = jax.grad(loss, argnums=(0, 1))(12.0, 0.1)
    for i, (x, h) in enumerate([(12.0, 1e-4), (0.1, 1e-6)]):
        args = [12.0, 0.1]
        args[i] = x + h
        fp = float(loss(*args))
        args[i] = x - h
        fm = float(loss(*args))
        np.testing.assert_allclose(float(g[i]), (fp - fm) / (2 * h), rtol=1e-4)


def test_safeguard_keeps_u_in_limits_when_the_search_is_cut_short(paper_cfg, paper_design):
    plant = paper_design[0]
    # one iteration: the search stops before the optimum on most constrained samples
    static = ng.Static(Np=20, N=3, n_constrained=4, qp_iterations=1)
    res = ng.rollout(ng.LoopSpec("ng-cmpc", static, 800, 0.01, trajectories=True), ng.params_from_config(paper_cfg),
                     jnp.asarray([50.0, 150.0, 200.0]), plant)
    assert float(jnp.max(jnp.abs(res.us))) <= 255.0
    # and the clip is the final word even if the solver's du were wrong
    d = paper_design[3]
    du, _ = qp.constrained_du(d, ng.Static(n_constrained=1), (0.0, 0.0, 0.0, -1e9), 250.0)
    assert float(du) == 5.0


# ------------------------------------------------------------------------------------------
# The real-time controller
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("controller,m", [("ng-cmpc", 3), ("cmpc", 12), pytest.param("cmpc", 3, marks=pytest.mark.slow),
                                          pytest.param("ng-cmpc", 12, marks=pytest.mark.slow)])
def test_realtime_engine_reproduces_jax_loop(controller, m):
    from ngmpc_jax.experiment import simulate

    cfg = ng.load_config(PAPER, [f"mpc.n_constrained={m}", "mpc.alpha=0.02"])
    a = simulate(cfg, controller=controller, trajectories=True, engine="jax")
    b = simulate(cfg, controller=controller, trajectories=True, engine="realtime")
    for ra, rb in zip(a["results"], b["results"]):
        assert ra["distance_mm"] == rb["distance_mm"]
        np.testing.assert_allclose(ra["u_pwm"], rb["u_pwm"], rtol=0, atol=1e-9)
        np.testing.assert_allclose(ra["y_mm"], rb["y_mm"], atol=1e-6)
        assert np.max(np.abs(rb["u_pwm"])) <= 255.0 and np.max(np.abs(ra["u_pwm"])) <= 255.0


def test_realtime_solves_qp_only_when_a_constraint_binds(paper_cfg, paper_design):
    plant, params, static, d = paper_design
    ctl = RealtimeController.from_design(d, params, static)
    simulate_plant_loop(ctl, plant.Ap, plant.Bp, plant.Cp, 100.0, 2000)
    assert 0 < ctl.qp_solves < 200  # the ramp saturates; the rest of the 20 s does not


def test_realtime_has_no_jax_on_its_path():
    code = ("import sys, numpy as np\n"
            "from ngmpc_jax.realtime import RealtimeController\n"
            "g = dict(A=np.eye(2), B=[0.0, 1.0], L0=[1.0], Omega=[[1.0]], Psi=[[0.1, 0.2]], K_obs=[0.5, 0.5],"
            " M=[[1.0]], Mdu=[[1.0]])\n"
            "c = RealtimeController(g, k=1.0, e_max=0.1)\n"
            "u = [c.step(0.0, 10.0) for _ in range(5)]\n"
            "assert 'jax' not in sys.modules, 'jax was imported'\n"
            "print('ok')\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert p.returncode == 0 and p.stdout.strip() == "ok", p.stderr


def test_valve_duties():
    assert valve_duties(255.0) == (255, 0)
    assert valve_duties(-255.0) == (0, 255)
    assert valve_duties(100.4) == (100, 0)
    assert valve_duties(-0.6) == (0, 1)
    assert valve_duties(0.0) == (0, 0)
    assert valve_duties(1e6) == (255, 0)
    with pytest.raises(ValueError):
        valve_duties(float("nan"))
