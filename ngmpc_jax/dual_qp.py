"""The exact QP of eq. (26), specified once: constants, data and the reference algorithm (NumPy).

Every implementation of the constrained law follows this module: the traced JAX solver
(:mod:`ngmpc_jax.qp`), the generated C (``ngmpc_jax/c/ngmpc_controller.c``), the
real-time controller's polishing step (:mod:`ngmpc_jax.realtime`) and the replay of
``ngmpc verify`` (:mod:`ngmpc_jax.gainfile`). It imports NumPy only.

Problem (``eta`` has ``N`` entries; the rows ``G (P, N)`` and bounds of :func:`row_bounds`)::

    minimise    1/2 eta' Omega eta + eta' q          (q = Psi xs)
    subject to  l <= G eta <= h                      (l <= 0 <= h: eta = 0 is feasible)

Projection form. With the Cholesky factor ``Omega = Lc Lc'`` and ``eta = T z``,
``T = Lc^-T`` (upper triangular), the cost is ``1/2 |z - z_u|^2`` plus a constant, where
``z_u = -Kz xs`` and ``Kz = Lc^-1 Psi``: the optimum is the Euclidean projection of the
unconstrained optimum ``z_u`` onto the polytope ``{z : l <= G T z <= h}``. Each row of
``G T`` is normalised, ``Ghat_i = (G T)_i / nu_i``, so that distances are geometric and
the problem's scale (PWM counts, the tuned ``R``) drops out; a row with
``nu_i = 0`` (a Laguerre function that vanishes, as with ``alpha = 0``) bounds nothing and
is dropped. The applied increment is ``du = c . z`` with ``c = T' L(0)``.

Algorithm: Goldfarb and Idnani's dual active-set method (Math. Programming 27, 1983),
which for this form needs no Hessian factor at all. Each two-sided row gives two one-sided
constraints ``n_j . z <= b_j``: ``j < P`` the upper bound (``n_j = Ghat_i``,
``b_j = h_i / nu_i``), ``j >= P`` the lower one (``n_j = -Ghat_i``, ``b_j = -l_i / nu_i``).
Starting at ``z = z_u`` with an empty active set:

1. Violations ``s_j = n_j . z - b_j``; in PWM counts ``v_j = nu_i s_j``. A constraint is
   violated if ``v_j > tau_j``,
   ``tau_j = TOL_FACTOR eps (nu_i sum_k |Ghat_ik| (|z_k| + |z_u,k|) + |bound_i|)``: the round-off
   of evaluating it, and of the steps that led from ``z_u`` to ``z`` (without the ``|z_u|`` term
   a search that reaches a vertex through the origin, ``z ~ 1e-14``, reads the round-off left in
   ``z`` as violations and goes on adding constraints on it: 3 to 11 iterations by the
   implementation's rounding, where 3 suffice). If none is (outside the active set), stop: optimal.
2. Otherwise add the most violated, ``p = argmax s_j`` (the first on ties), with
   multiplier ``u_p = 0``, and step until it is active:
   with ``Q R`` the QR factorisation of the active normals (modified Gram-Schmidt, twice,
   in slot order), ``w = Q' n_p``, the primal direction ``d = n_p - Q w`` (orthogonalised
   once more) and the dual direction ``r = R^-1 w``:

   * partial step ``t1 = min u_i / r_i`` over active slots with ``r_i > 0`` (slot ``k``);
   * full step ``t2 = s_p / (d . d)``, or infinite if ``|d| <= DEP_FACTOR eps``
     (``n_p`` depends on the active normals);
   * ``t = min(t1, t2)``; ``z -= t d`` (if ``t2`` is finite); ``u_S -= t r``; ``u_p += t``;
   * if ``t2 <= t1``, ``p`` joins the active set (the first free slot); otherwise slot
     ``k`` leaves it and the step towards ``p`` goes on;
   * if both are infinite, ``n_p`` is a non-positive combination of the active normals:
     the active constraints imply it (``eta = 0`` is feasible), so its violation is
     round-off; it is set aside until the active set next changes.

   Each step is one iteration; at most ``max_iterations``.
3. Polish: ``z`` is recomputed as the projection of ``z_u`` onto the active set's affine
   hull, ``z = z_u - Q (Q' z_u) + Q R^-T b_S``.

Why this is exact where a primal method was not: the active normals stay linearly
independent (a dependent constraint replaces one, through the partial step), a constraint
joins only if it is violated by more than its own round-off, so nearly parallel rows (small
``alpha``, long ``n_constrained``) never enter together by accident, and nothing depends
on the conditioning of a Gram matrix. Every iterate satisfies the stationarity
``z = z_u - sum u_j n_j`` with ``u >= 0``; the search ends when it is also primal feasible,
i.e. at the KKT point. Tests compare it with a brute-force enumeration of active sets on
10^5 hostile instances (tests/test_qp.py).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["TOL_FACTOR", "DEP_FACTOR", "METHOD", "default_iterations", "n_rows", "stack_rows", "prepare",
           "row_bounds", "solve", "QPFacts"]

METHOD = "dual-active-set"   # the gain file's mpc.qp.method
TOL_FACTOR = 8.0             # violation tolerance, in units of eps times the terms' magnitude
DEP_FACTOR = 4096.0          # |d| below DEP_FACTOR eps: the new normal depends on the active ones


def n_rows(m: int, has_rate_limits: bool) -> int:
    """``P``: ``m`` amplitude rows, plus ``m - 1`` rate rows if rate limits are set."""
    return 2 * m - 1 if has_rate_limits else m


def default_iterations(m: int, N: int, has_rate_limits: bool) -> int:
    """The iteration limit: ``3 (P + N)`` steps (never reached on 10^5 hostile instances)."""
    return 3 * (n_rows(m, has_rate_limits) + N)


def stack_rows(M, Mdu, has_rate_limits: bool, xp=np):
    """``G``: the ``m`` amplitude rows, then rows ``1 .. m-1`` of ``Mdu`` with rate limits.

    ``Mdu[0] = M[0] = L(0)'``: the first sample's rate and amplitude limits bound the same
    functional, so they share one row (bounds intersected in :func:`row_bounds`).
    """
    return xp.concatenate([M, Mdu[1:]], axis=0) if has_rate_limits else M


def row_bounds(m: int, u_prev: float, u_min: float, u_max: float, du_min, du_max):
    """``(l, h)`` of shape ``(P,)`` (NumPy float64) for the rows of :func:`stack_rows`."""
    lo = np.full(m, u_min - u_prev)
    hi = np.full(m, u_max - u_prev)
    if du_min is None and du_max is None:
        return lo, hi
    d_lo = -math.inf if du_min is None else float(du_min)
    d_hi = math.inf if du_max is None else float(du_max)
    lo[0] = max(lo[0], d_lo)
    hi[0] = min(hi[0], d_hi)
    return np.r_[lo, np.full(m - 1, d_lo)], np.r_[hi, np.full(m - 1, d_hi)]


class QPFacts(dict):
    """The state-independent QP data of one design: ``T``, ``Kz``, ``Ghat``, ``nu``, ``c``."""


def prepare(Omega, Psi, G, L0) -> QPFacts:
    """``T = Lc^-T``, ``Kz = Lc^-1 Psi``, normalised rows ``Ghat``, norms ``nu`` and ``c = T' L0``."""
    Omega, Psi, G, L0 = (np.asarray(x, np.float64) for x in (Omega, Psi, G, L0))
    Lc = np.linalg.cholesky(Omega)
    N = Lc.shape[0]
    T = _solve_lower(Lc, np.eye(N)).T
    Kz = _solve_lower(Lc, Psi)
    A = G @ T
    nu2 = np.sum(A * A, axis=1)
    live = nu2 > np.finfo(np.float64).tiny
    nu = np.where(live, np.sqrt(np.where(live, nu2, 1.0)), 0.0)
    Ghat = np.where(live[:, None], A / np.where(live, nu, 1.0)[:, None], 0.0)
    return QPFacts(T=T, Kz=Kz, Ghat=Ghat, nu=nu, c=T.T @ L0)


def _solve_lower(L, B):
    """Forward substitution ``L X = B`` (row by row, as the C does)."""
    B = np.array(B, np.float64, copy=True)
    X = np.zeros_like(B)
    for i in range(L.shape[0]):
        X[i] = (B[i] - L[i, :i] @ X[:i]) / L[i, i]
    return X


def _qr(normals, active):
    """Modified Gram-Schmidt, twice, over the active slots: ``Q (N, S)`` columns, ``R (S, S)``."""
    N, S = normals.shape
    Q = np.zeros((N, S))
    R = np.eye(S)
    for i in range(S):
        if not active[i]:
            continue
        v = normals[:, i].copy()
        for _ in range(2):
            for j in range(i):
                c = Q[:, j] @ v
                R[j, i] += c
                v = v - c * Q[:, j]
        R[i, i] = math.sqrt(v @ v)
        Q[:, i] = v / R[i, i]
    return Q, R


def _back(R, w, active):
    """``R^-1 w`` on the active slots (``R`` upper triangular, identity elsewhere)."""
    S = len(w)
    x = np.zeros(S)
    for i in reversed(range(S)):
        if active[i]:
            x[i] = (w[i] - R[i, i + 1:] @ x[i + 1:]) / R[i, i]
    return x


def _forward_t(R, b, active):
    """``R^-T b`` on the active slots."""
    S = len(b)
    x = np.zeros(S)
    for i in range(S):
        if active[i]:
            x[i] = (b[i] - R[:i, i] @ x[:i]) / R[i, i]
    return x


def solve(facts: QPFacts, z_u, l, h, max_iterations: int):
    """The algorithm of the module docstring, in float64.

    Returns ``(z, slots, u, done, iterations)``: ``slots (N,)`` the active one-sided
    constraints (``-1`` for a free slot), ``u`` their multipliers, ``done`` False only if
    the iteration limit cut the search short.
    """
    Ghat, nu = np.asarray(facts["Ghat"]), np.asarray(facts["nu"])
    P, N = Ghat.shape
    eps = np.finfo(np.float64).eps
    z_u = np.asarray(z_u, np.float64)
    l, h = np.asarray(l, np.float64), np.asarray(h, np.float64)
    live = nu > 0
    nun = np.where(live, nu, 1.0)
    bound = np.concatenate([h, -l])                      # counts, per one-sided constraint
    b = np.concatenate([h / nun, -l / nun])              # normalised
    sign = np.concatenate([np.ones(P), -np.ones(P)])
    rows = np.concatenate([np.arange(P), np.arange(P)])
    valid = np.concatenate([live & np.isfinite(h), live & np.isfinite(l)])
    nu2 = np.concatenate([nu, nu])
    z = z_u.copy()
    slots = -np.ones(N, np.int64)
    u = np.zeros(N)
    p, u_p, it, done = -1, 0.0, 0, False
    skip = np.zeros(2 * P, bool)   # implied by the active set (see step 2)
    while True:
        Gz = Ghat @ z
        s = sign * Gz[rows] - b
        v = nu2 * s
        mag = np.abs(Ghat) @ (np.abs(z) + np.abs(z_u))
        tau = TOL_FACTOR * eps * (nu2 * mag[rows] + np.where(valid, np.abs(bound), 0.0))
        if p < 0:
            cand = valid & (v > tau) & ~skip
            cand[slots[slots >= 0]] = False
            if not cand.any():
                done = True
                break
            score = np.where(cand, s, -np.inf)
            p, u_p = int(np.argmax(score)), 0.0
        if it >= max_iterations:
            break
        active = slots >= 0
        normals = np.zeros((N, N))
        for i in range(N):
            if active[i]:
                normals[:, i] = sign[slots[i]] * Ghat[rows[slots[i]]]
        n_p = sign[p] * Ghat[rows[p]]
        Q, R = _qr(normals, active)
        w = Q.T @ n_p
        d = n_p - Q @ w
        d = d - Q @ (Q.T @ d)
        r = _back(R, w, active)
        t1, k = math.inf, -1
        for i in range(N):
            if active[i] and r[i] > 0 and u[i] / r[i] < t1:
                t1, k = u[i] / r[i], i
        dd = d @ d
        t2 = s[p] / dd if math.sqrt(dd) > DEP_FACTOR * eps else math.inf
        t = min(t1, t2)
        it += 1
        if not math.isfinite(t):
            skip[p], p = True, -1   # implied by the active set: its violation is round-off
            continue
        skip[:] = False
        if math.isfinite(t2):
            z = z - t * d
        u = np.where(active, u - t * r, 0.0)
        u_p += t
        if t2 <= t1:
            free = int(np.argmax(~active))
            slots[free], u[free] = p, u_p
            p = -1
        else:
            slots[k], u[k] = -1, 0.0
    active = slots >= 0
    if active.any():
        normals = np.zeros((N, N))
        bs = np.zeros(N)
        for i in range(N):
            if active[i]:
                normals[:, i] = sign[slots[i]] * Ghat[rows[slots[i]]]
                bs[i] = b[slots[i]]
        Q, R = _qr(normals, active)
        z = z_u - Q @ (Q.T @ z_u) + Q @ _forward_t(R, bs, active)
    return z, slots, u, done, it
