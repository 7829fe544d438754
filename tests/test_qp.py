"""The in-loop QP of eq. (26): against piqp, KKT conditions, gradients, the safeguard,
and the real-time controller against the JAX loop."""

import functools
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
from ngmpc_jax import qp
from ngmpc_jax.realtime import PIQP_SETTINGS, RealtimeController, simulate_plant_loop, valve_duties

from .conftest import PAPER


def _designs(rng, n, static, plant):
    alpha = rng.uniform(0.0, 0.9, n)
    R = np.exp(rng.uniform(np.log(0.01), np.log(10.0), n))
    params = ng.Params(k=jnp.zeros(n), e_max=jnp.full(n, 0.1), R=jnp.asarray(R), alpha=jnp.asarray(alpha),
                       poles=jnp.tile(jnp.array([0.1, 0.2, 0.3, 0.4]), (n, 1)))
    return jax.vmap(lambda p: ng.make_design(plant, p, static))(params)


def _instances(seed, n, static, plant):
    """Random design parameters, states and u(k-1); about a third have active constraints."""
    rng = np.random.default_rng(seed)
    d = _designs(rng, n, static, plant)
    xs = np.c_[rng.normal(0, 300, (n, 3)), rng.normal(0, 30, (n, 1))]
    u_prev = rng.uniform(static.u_min, static.u_max, n)
    eta_u = -np.einsum("bij,bj->bi", np.asarray(d.K_eta), xs)
    return d, xs, u_prev, eta_u


def _solve_batch(static, d, eta_u, u_prev, dtype=jnp.float64):
    def one(qd, eu, u):
        l, h = qp.row_bounds(static, u, dtype)
        eta, s, lam = qp.solve_eta(qd, eu, l, h, qp.default_iterations(static))
        return eta, s.done, lam, s.side

    qd = jax.tree.map(lambda x: x.astype(dtype), d.qp)
    return jax.jit(jax.vmap(one))(qd, jnp.asarray(eta_u, dtype), jnp.asarray(u_prev, dtype))


def _piqp(static, d, i, xs, u_prev):
    """piqp's solution, and the same polished on piqp's own active set.

    piqp is an interior-point method: it stops a little inside the active constraints
    (about 1e-6 in eta on a few instances in 10,000, with a slightly higher objective).
    Polishing, as OSQP does it, takes the active set from piqp's multipliers and
    solves that KKT system with NumPy; it is independent of the code under test.
    """
    G = np.asarray(d.qp.G[i])
    l, h = (np.asarray(x) for x in qp.row_bounds(static, u_prev, jnp.float64))
    Gi = np.vstack([G[np.isfinite(h)], -G[np.isfinite(l)]])
    hi = np.r_[h[np.isfinite(h)], -l[np.isfinite(l)]]
    Om, f = np.asarray(d.Omega[i]), np.asarray(d.Psi[i]) @ xs
    sol = qpsolvers.solve_problem(qpsolvers.Problem(Om, f, Gi, hi), solver="piqp", **PIQP_SETTINGS)
    x, z = sol.x, sol.z
    act = (z > 1e-7 * max(1.0, np.abs(z).max())) & (Gi @ x > hi - 1e-6 * (1.0 + np.abs(hi)))
    polished = x
    if act.any():
        Ga = Gi[act]
        n, k = Om.shape[0], Ga.shape[0]
        K = np.block([[Om, Ga.T], [Ga, np.zeros((k, k))]])
        sol_kkt = np.linalg.lstsq(K, np.r_[-f, hi[act]], rcond=None)[0]
        xp, lam = sol_kkt[:n], sol_kkt[n:]
        # keep the polished point only if it satisfies the KKT conditions
        if np.all(Gi @ xp <= hi + 1e-9) and np.all(lam >= -1e-9 * (1.0 + np.abs(lam).max())):
            polished = xp
    return x, polished, Gi, hi


GROUPS = [  # (N, n_constrained, rate limits, instances): 10,000 in all
    (3, 3, False, 3000),
    (3, 5, True, 3000),
    (4, 2, False, 2000),
    (2, 4, True, 2000),
]


@pytest.mark.parametrize("N,m,rates,n", GROUPS)
def test_active_set_agrees_with_piqp_on_random_instances(paper_design, N, m, rates, n):
    plant = paper_design[0]
    static = ng.Static(Np=20, N=N, n_constrained=m, du_min=-60.0 if rates else None, du_max=80.0 if rates else None)
    d, xs, u_prev, eta_u = _instances(N * 100 + m, n, static, plant)
    eta, done, _, side = _solve_batch(static, d, eta_u, u_prev)
    eta = np.asarray(eta)
    assert bool(np.all(done)), "the active-set search did not finish within its iteration limit"
    n_active = n_raw_close = 0
    for i in range(n):
        raw, polished, Gi, hi = _piqp(static, d, i, xs[i], u_prev[i])
        assert raw is not None
        np.testing.assert_allclose(eta[i], polished, atol=1e-6, err_msg=f"instance {i}")
        assert np.max(Gi @ eta[i] - hi) <= 1e-9
        n_raw_close += bool(np.max(np.abs(eta[i] - raw)) <= 1e-6)
        n_active += bool(np.any(np.asarray(side[i]) != 0))
    assert n_active > n // 5, "too few instances exercise the constraints"
    # raw piqp (no polishing) agrees to 1e-6 on all but a handful
    assert n_raw_close >= 0.998 * n, f"raw piqp within 1e-6 on {n_raw_close} of {n}"


@pytest.mark.parametrize("rates", [False, True])
def test_float32_accuracy_of_the_solver(paper_design, rates):
    """float32 solves, as documented in docs/qp.md: relative to 1 + max|eta|, p99 below 1e-5;
    a few near-degenerate instances in 1,000 end elsewhere, always finite and feasible."""
    static = ng.Static(Np=20, N=3, n_constrained=5 if rates else 3,
                       du_min=-60.0 if rates else None, du_max=80.0 if rates else None)
    d, xs, u_prev, eta_u = _instances(7, 5000, static, paper_design[0])
    e64 = np.asarray(_solve_batch(static, d, eta_u, u_prev)[0])
    e32, done, _, _ = _solve_batch(static, d, eta_u, u_prev, jnp.float32)
    e32, done = np.asarray(e32, dtype=np.float64), np.asarray(done)
    assert np.all(np.isfinite(e32))
    rel = np.max(np.abs(e32 - e64), axis=1) / (1.0 + np.max(np.abs(e64), axis=1))
    assert np.quantile(rel, 0.99) < 1e-5
    assert np.mean(done) >= 0.999
    # near-degenerate instances (working-set Gram condition ~1e16) can end on another face
    assert np.mean(rel > 1e-3) <= (0.003 if rates else 0.0005)
    # the first sample (the applied input, clipped again by the safeguard) is within 1e-3
    # counts everywhere; predicted future samples are within 0.1 counts except on a few
    # near-degenerate instances (docs/qp.md)
    bad_future = 0
    for i in range(len(e32)):
        l, h = (np.asarray(x) for x in qp.row_bounds(static, u_prev[i], jnp.float64))
        g = np.asarray(d.qp.G[i]) @ e32[i]
        assert l[0] - 1e-3 <= g[0] <= h[0] + 1e-3
        bad_future += bool(np.any(g > h + 0.1) or np.any(g < l - 0.1))
    assert bad_future <= (0.0005 * len(e32) if rates else 0)


@functools.lru_cache(maxsize=None)
def _jitted_instance(m: int, rates: bool):
    static = ng.Static(Np=20, N=3, n_constrained=m, du_min=-30.0 if rates else None, du_max=45.0 if rates else None)

    @jax.jit
    def solve(plant, alpha, R, xs, u_prev):
        p = ng.Params(k=0.0, e_max=0.1, R=R, alpha=alpha, poles=jnp.array([0.1, 0.2, 0.3, 0.4]))
        d = ng.make_design(plant, p, static)
        l, h = qp.row_bounds(static, u_prev, jnp.float64)
        eta, s, lam = qp.solve_eta(d.qp, -d.K_eta @ xs, l, h, qp.default_iterations(static))
        return eta, s, lam, d, l, h

    return solve


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), m=st.integers(2, 6), rates=st.booleans(), scale=st.floats(1.0, 2000.0))
def test_kkt_conditions_and_feasibility(paper_design, seed, m, rates, scale):
    rng = np.random.default_rng(seed)
    xs = rng.normal(0, scale, 4)
    eta, s, lam, d0, l, h = _jitted_instance(m, rates)(
        paper_design[0], rng.uniform(0.0, 0.9), np.exp(rng.uniform(np.log(0.01), np.log(10.0))),
        jnp.asarray(xs), rng.uniform(-255, 255))
    eta, lam, side = np.asarray(eta), np.asarray(lam), np.asarray(s.side)
    G, l, h = np.asarray(d0.qp.G), np.asarray(l), np.asarray(h)
    Om, f = np.asarray(d0.Omega), np.asarray(d0.Psi) @ xs
    assert bool(s.done)
    tol = 1e-9 * (1 + np.abs(eta).max() + 255)
    # primal feasibility
    assert np.all(G @ eta <= h + tol) and np.all(G @ eta >= l - tol)
    # stationarity: Omega eta + f + G^T lambda = 0
    np.testing.assert_allclose(Om @ eta + f + G.T @ lam, 0.0, atol=1e-8 * (1 + np.abs(f).max()))
    # dual feasibility and complementarity (lambda >= 0 on upper, <= 0 on lower, 0 if inactive)
    assert np.all(side * lam >= -1e-8 * (1 + np.abs(lam).max()))
    assert np.all(lam[side == 0] == 0)
    np.testing.assert_allclose((G @ eta)[side > 0], h[side > 0], atol=tol)
    np.testing.assert_allclose((G @ eta)[side < 0], l[side < 0], atol=tol)


def test_gradients_through_the_qp_at_active_constraints(paper_design):
    plant = paper_design[0]
    static = ng.Static(Np=20, N=3, n_constrained=3)
    xs = jnp.array([120.0, 80.0, 40.0, -60.0])

    def du(R, alpha, u_prev, x0):
        p = ng.Params(k=0.0, e_max=0.1, R=R, alpha=alpha, poles=jnp.array([0.1, 0.2, 0.3, 0.4]))
        d = ng.make_design(plant, p, static)
        x = (x0, xs[1], xs[2], xs[3])
        return qp.constrained_du(d, static, x, u_prev)

    args = (0.1, 0.1, 100.0, 120.0)
    # the instance has an active constraint that is not the first sample's (a genuine QP)
    d = ng.make_design(plant, ng.Params(0.0, 0.1, 0.1, 0.1, jnp.array([0.1, 0.2, 0.3, 0.4])), static)
    eta_u = -np.asarray(d.K_eta) @ np.asarray(xs)
    l, h = qp.row_bounds(static, 100.0, jnp.float64)
    _, s, _ = qp.solve_eta(d.qp, jnp.asarray(eta_u), l, h, 20)
    assert np.any(np.asarray(s.side) != 0)
    check_grads(du, args, order=1, modes=("fwd", "rev"), eps=1e-4, atol=1e-6, rtol=1e-5)


def test_rollout_gradient_with_qp_matches_finite_differences(paper_cfg, paper_design):
    plant = paper_design[0]
    static = ng.Static(Np=20, N=3, n_constrained=3)
    base = ng.params_from_config(paper_cfg)

    def loss(k, R):
        res = ng.rollout(base._replace(k=k, R=R), jnp.asarray([80.0]), plant, static=static, steps=120, Ts=0.01)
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
    # one iteration: the search stops at its first feasible iterate on most constrained samples
    static = ng.Static(Np=20, N=3, n_constrained=4, qp_iterations=1)
    res = ng.rollout(ng.params_from_config(paper_cfg), jnp.asarray([50.0, 150.0, 200.0]), plant, static=static,
                     steps=800, Ts=0.01, trajectories=True)
    assert float(jnp.max(jnp.abs(res.us))) <= 255.0
    # and the clip is the final word even if the solver's du were wrong
    d = paper_design[3]
    du = qp.constrained_du(d, ng.Static(n_constrained=1), (0.0, 0.0, 0.0, -1e9), 250.0)
    assert float(du) == 5.0


@pytest.mark.parametrize("controller", ["cmpc", "ng-cmpc"])
def test_realtime_engine_reproduces_jax_loop_n_constrained_3(controller):
    from ngmpc_jax.experiment import simulate

    cfg = ng.load_config(PAPER, ["mpc.n_constrained=3"])
    a = simulate(cfg, controller=controller, trajectories=True, engine="jax")
    b = simulate(cfg, controller=controller, trajectories=True, engine="realtime")
    for ra, rb in zip(a["results"], b["results"]):
        assert ra["distance_mm"] == rb["distance_mm"]
        np.testing.assert_allclose(ra["y_mm"], rb["y_mm"], atol=1e-6)
        assert np.max(np.abs(rb["u_pwm"])) <= 255.0 and np.max(np.abs(ra["u_pwm"])) <= 255.0
        for key in ("rise_time_s", "settling_time_s", "overshoot_pct"):
            assert ra[key] == pytest.approx(rb[key], abs=1e-6)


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
