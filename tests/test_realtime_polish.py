"""The real-time controller's polish of piqp's answer (ngmpc_jax.realtime._polish): its fast path,
the projection onto the rows piqp found active (_projection), against brute-force enumeration."""

import numpy as np
import pytest
import qpsolvers

from ngmpc_jax import realtime

from . import reference


def _instance(rng, P, N):
    Ghat = rng.normal(size=(P, N))
    nu = rng.uniform(0.5, 2.0, P)
    z_u = rng.normal(scale=3.0, size=N)
    c = rng.normal(scale=1.0, size=P)
    w = rng.uniform(1.0, 4.0, P)
    l, h = c - w, c + w
    l[rng.uniform(size=P) < 0.2] = -np.inf     # one-sided rows
    return Ghat, nu, z_u, l, h


def _optimum(Ghat, nu, z_u, l, h):
    """min 1/2 |z - z_u|^2 over l <= nu Ghat z <= h, by enumeration (tests/reference.py)."""
    G = nu[:, None] * Ghat
    x, _ = reference.enumerate_qp(np.eye(len(z_u)), -z_u, G, np.where(np.isfinite(l), l, -1e30), h)
    return x


@pytest.mark.parametrize("N", [1, 2, 3])
def test_projection_onto_the_optimums_active_rows_is_the_optimum(N):
    rng = np.random.default_rng(2026 + N)
    checked = 0
    for _ in range(150):
        Ghat, nu, z_u, l, h = _instance(rng, 6, N)
        x = _optimum(Ghat, nu, z_u, l, h)
        if x is None:
            continue
        g = nu * (Ghat @ x)
        up, lo = np.abs(g - h) < 1e-9 * (1 + np.abs(h)), np.abs(g - l) < 1e-9 * (1 + np.abs(l))
        if not (up | lo).any():
            assert realtime._projection(Ghat, nu, z_u, l, h, up, lo) is None   # no row: not its case
            continue
        z = realtime._projection(Ghat, nu, z_u, l, h, up, lo)
        if (up | lo).sum() > N:
            assert z is None
            continue
        assert z is not None
        np.testing.assert_allclose(z, x, atol=1e-9, rtol=1e-9)
        checked += 1
    assert checked >= 20, checked


def test_a_row_the_optimum_leaves_inside_is_refused_or_caught():
    """A row forced to its bound that the optimum leaves inside: the projection says no (a negative
    multiplier), or its point violates a row or costs more, and _polish, given that row as piqp's
    candidate, still returns the optimum."""
    rng = np.random.default_rng(7)
    refused = tried = 0
    for _ in range(300):
        Ghat, nu, z_u, l, h = _instance(rng, 6, 3)
        x = _optimum(Ghat, nu, z_u, l, h)
        if x is None:
            continue
        g = nu * (Ghat @ x)
        up = np.abs(g - h) < 1e-9 * (1 + np.abs(h))
        lo = np.abs(g - l) < 1e-9 * (1 + np.abs(l))
        inside = np.flatnonzero(~up & ~lo & (g < h - 0.1))
        if len(inside) == 0 or (up | lo).sum() >= 3:
            continue
        tried += 1
        up2 = up.copy()
        up2[inside[0]] = True
        z = realtime._projection(Ghat, nu, z_u, l, h, up2, lo)
        if z is None:
            refused += 1
        else:   # a point on that row's bound: not the optimum, which is strictly inside it
            assert abs(nu[inside[0]] * Ghat[inside[0]] @ z - h[inside[0]]) < 1e-9 * (1 + abs(h[inside[0]]))
            assert np.sum((z - z_u) ** 2) > np.sum((x - z_u) ** 2) - 1e-12 or realtime._violated(
                Ghat, nu, z, z_u, l, h).any()
        # _polish from a point on that wrong bound (piqp's answer replaced) finds the optimum anyway
        G = nu[:, None] * Ghat
        eta = np.linalg.lstsq(G[up2], np.where(up2, h, 0)[up2], rcond=None)[0]
        zp, done = realtime._polish({"Ghat": Ghat, "nu": nu}, G, z_u, l, h, eta)
        assert done
        np.testing.assert_allclose(zp, x, atol=1e-9, rtol=1e-9)
    assert tried >= 20 and refused >= 5, (tried, refused)


def test_polish_of_piqps_answers_is_the_optimum():
    rng = np.random.default_rng(11)
    n = 0
    for _ in range(120):
        Ghat, nu, z_u, l, h = _instance(rng, 6, 3)
        x = _optimum(Ghat, nu, z_u, l, h)
        if x is None:
            continue
        G = nu[:, None] * Ghat
        fh, fl = np.isfinite(h), np.isfinite(l)
        sol = qpsolvers.solve_qp(np.eye(3), -z_u, np.vstack([G[fh], -G[fl]]), np.r_[h[fh], -l[fl]], solver="piqp",
                                 **realtime.PIQP_SETTINGS)
        z, done = realtime._polish({"Ghat": Ghat, "nu": nu}, G, z_u, l, h, sol)
        assert done
        np.testing.assert_allclose(z, x, atol=1e-9, rtol=1e-9)
        n += 1
    assert n >= 40, n


def test_nearly_parallel_rows_at_a_vertex_at_zero():
    """Two rows at an angle down to 1e-8, both bounds 0 (u(k-1) at a limit), z_u in the vertex's normal
    cone: the optimum is 0, and the projection gets it to round-off as dual_qp.solve does (forming
    A z_u - b first multiplied its round-off by the rows' condition number: 3e-10 of |z_u| at 1e-6)."""
    from ngmpc_jax import dual_qp

    rng = np.random.default_rng(0)
    for th in (1e-2, 1e-4, 1e-6, 1e-8):
        for _ in range(50):
            a = rng.normal(size=2)
            a /= np.linalg.norm(a)
            rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
            Ghat, nu = np.array([a, rot @ a]), np.ones(2)
            l, h = np.full(2, -5.0), np.zeros(2)
            z_u = Ghat.T @ rng.uniform(1, 10, 2) * 1e3
            z = realtime._projection(Ghat, nu, z_u, l, h, np.ones(2, bool), np.zeros(2, bool))
            zd = dual_qp.solve({"Ghat": Ghat, "nu": nu}, z_u, l, h, 20)[0]
            n = np.linalg.norm(z_u)
            if z is not None:   # refused only where the rows are numerically dependent
                # as close to 0 as the active-set solve's answer, or to round-off of z_u
                assert np.linalg.norm(z) <= max(1e-12 * n, 2 * np.linalg.norm(zd)), (th, np.linalg.norm(z) / n)
            else:
                assert th <= 1e-8


def test_polish_takes_the_fast_path_on_piqps_answers(monkeypatch):
    """The point of the projection: on well-posed instances the active-set solve is not called."""
    from ngmpc_jax import dual_qp

    calls = []
    solve = dual_qp.solve
    monkeypatch.setattr(dual_qp, "solve", lambda *a, **k: calls.append(1) or solve(*a, **k))
    rng = np.random.default_rng(11)
    n = 0
    for _ in range(120):
        Ghat, nu, z_u, l, h = _instance(rng, 6, 3)
        G = nu[:, None] * Ghat
        fh, fl = np.isfinite(h), np.isfinite(l)
        sol = qpsolvers.solve_qp(np.eye(3), -z_u, np.vstack([G[fh], -G[fl]]), np.r_[h[fh], -l[fl]], solver="piqp",
                                 **realtime.PIQP_SETTINGS)
        if sol is None:
            continue
        realtime._polish({"Ghat": Ghat, "nu": nu}, G, z_u, l, h, sol)
        n += 1
    assert n >= 40 and len(calls) <= 0.1 * n, (len(calls), n)


@pytest.mark.xfail(strict=True, reason="known defect, found 2026-12-25 and not fixed: on three exactly parallel "
                   "rows with bounds at 0 (a degenerate vertex) dual_qp.solve drops an active slot, a multiplier "
                   "jumps to 6e17 and it stops with done=True at a point that violates a row by 4.2e7 "
                   "(the JAX and C searches are the same algorithm, not checked on this instance); the controllers' final clip keeps the command "
                   "within its limits. Remove this mark when it is fixed.")
def test_dual_qp_on_exactly_parallel_rows_at_a_degenerate_vertex():
    """A hostile instance a review's sweep found (N 3, P 10; rows 0, 1 and 6 parallel, 2 and 5 equal).
    The answer must be feasible to round-off, or say that the search was cut (done False)."""
    from ngmpc_jax import dual_qp

    Omega = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    Psi = np.array([[1.8503156127202758, 1.3903498581423375, 0.7971577400995535], [-0.08007382582369177, -0.841409141108103, -1.3068571850167459], [-0.630712488029011, -2.2019400510319014, -0.8367579425418514]])
    G = np.array([[-2.8714526911950475, -8.168198698621689, -1.2097747416863287], [-3.4779598456568865, -9.893482547100772, -1.465302906356158], [0.07325109320959025, 0.02894337836807794, 0.0019617606164729416], [0.0009661466355167232, -0.00014328577690353716, -0.0034206068232709714], [0.0004919296530954227, -7.295634009761036e-05, -0.001741658942943478], [0.07325109320959025, 0.02894337836807794, 0.0019617606164729416], [-6.955919691313773, -19.786965094201545, -2.930605812712316], [0.021274767905400425, 0.010337774763728682, -0.015430961070871536], [-1382.6921105824713, 247.6356898635837, 692.5826217237178], [-0.008439103170959857, -0.007860594353707713, -0.003790659869813498]])
    xs = np.array([-10495.84989738108, -735.5845432329302, -3855.6334248990543])
    l = np.array([0.0, -60.855826310957696, -202.27536125990733, -309.2484637124128, -289.17841799660147, 0.0, -101.61959467740263, -np.inf, 0.0, -280.5191016749488])
    h = np.array([0.0, np.inf, 246.97283573077246, 0.0, np.inf, 143.86415009281052, 0.0, 0.0, 65.84013399959342, 231.15698192951783])
    facts = dual_qp.prepare(Omega, Psi, G, np.ones(3))
    z_u = -(facts["Kz"] @ xs)
    z, _, _, done, _ = dual_qp.solve(facts, z_u, l, h, 20)
    g = facts["nu"] * (facts["Ghat"] @ z)
    scale = 1e-9 * (1.0 + np.abs(np.where(np.isfinite(h), h, 0.0)) + np.abs(np.where(np.isfinite(l), l, 0.0)))
    feasible = bool(np.all(g <= h + scale) and np.all(g >= l - scale))
    assert feasible or not done, (done, float(np.nanmax(np.r_[g - h, l - g])))
