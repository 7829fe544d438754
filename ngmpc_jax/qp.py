"""The input-constrained problem of eq. (26), solved inside the traced loop.

Problem at each sample (``eta`` has ``N`` entries, ``m = n_constrained``)::

    minimise    1/2 eta^T Omega eta + eta^T Psi xs
    subject to  u_min - u(k-1) <= M eta   <= u_max - u(k-1)     (m rows, eq. 26)
                du_min         <= Mdu eta <= du_max              (m rows, if rate limits are set)

Stack the constrained functionals as ``G`` (``P = m`` rows, or ``2m - 1``
with rate limits: ``Mdu[0] = M[0] = L(0)^T`` share a row) with
lower and upper bounds ``l <= G eta <= h``. The unconstrained optimum is
``eta_u = -Omega^-1 Psi xs``.

``m = 1`` (with or without rate limits)
    Every constraint acts on ``L(0)^T eta``; the optimum is the unconstrained
    ``du`` clipped to the intersection of the intervals, exactly.

``m > 1``: primal active-set method (Nocedal and Wright, Alg. 16.3)
    ``eta = 0`` (``du = 0``) is always feasible, because ``u(k-1)`` is inside
    the limits and ``du_min <= 0 <= du_max`` (config.py rejects any other rate
    window as infeasible). Starting there with an empty working
    set ``W``, each iteration solves the equality-constrained problem on ``W``
    in range-space form,
    ``lambda_W = (G_W Omega^-1 G_W^T)^-1 (G_W eta_u - b_W)``,
    ``eta_W = eta_u - Omega^-1 G_W^T lambda_W``,
    then steps towards ``eta_W`` until the first blocking constraint, which
    joins ``W``. At ``eta_W`` it stops if every multiplier has the right sign
    (``lambda >= 0`` on upper bounds, ``<= 0`` on lower ones); otherwise it drops
    the most negative one. Every iterate is feasible, so stopping at the
    iteration limit still gives admissible inputs. The loop has fixed shapes and
    a bounded count (``lax.while_loop``; default limit ``3 (P + N)``).

Exactness and gradients
    When the search stops, ``eta`` is the solution of the KKT system on its
    final working set, hence exact on that active set. The derivative is defined
    by a ``custom_jvp`` rule: the derivative of that closed-form KKT solution
    with the working set held fixed, which is the implicit-function derivative
    of the KKT conditions for a non-degenerate active set (forward and reverse
    mode; checked against finite differences at active constraints). A search
    cut off by the iteration limit returns its last (feasible) iterate with a
    zero derivative.

Safeguard
    The returned ``du`` is clipped so that ``u = u(k-1) + du`` is in
    ``[u_min, u_max]`` (and ``du`` in the rate window), and a non-finite ``du``
    becomes 0 (hold the input). On exact arithmetic neither does anything;
    they stop round-off, or a search cut short, from ever commanding more than
    the valve allows. A row joins the working set only while it has fewer than
    ``N`` rows and only if the step moves towards it by more than round-off, so
    a float32 search cannot build a singular working set.
"""

from __future__ import annotations

from . import _x64  # noqa: F401  (float64 on)

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._soa import dot, matvec

__all__ = ["QPData", "qp_data", "constrained_du", "du_bounds", "solve_eta", "row_bounds", "default_iterations", "n_rows"]


class QPData(NamedTuple):
    """Design-time QP quantities for one parameter set (independent of the state).

    ``G (P, N)`` constrained functionals; ``W = Omega^-1 G^T (N, P)``;
    ``H = G Omega^-1 G^T (P, P)``; ``c = W^T L(0) (P,)`` maps multipliers to ``du``.
    """

    G: object
    W: object
    H: object
    c: object


def qp_data(Omega, L0, M, Mdu, static) -> QPData:
    """Stack the constrained rows and precompute ``Omega^-1 G^T`` and the Gram matrix."""
    rows = [M]
    if static.has_rate_limits:
        # Mdu[0] = L(0)^T = M[0]: the first sample's rate and amplitude limits bound the same
        # functional, so they share one row (bounds intersected in row_bounds); two identical
        # rows would make the working-set Gram matrix singular when both bind.
        rows.append(Mdu[1:])
    G = jnp.concatenate(rows, axis=0)
    W = jnp.linalg.solve(Omega, G.T)
    H = G @ W
    return QPData(G, W, H, W.T @ L0)


def n_rows(static) -> int:
    """``P``: ``m`` amplitude rows, plus ``m - 1`` rate rows if rate limits are set."""
    m = static.n_constrained
    return 2 * m - 1 if static.has_rate_limits else m


def default_iterations(static) -> int:
    P = n_rows(static)
    return static.qp_iterations or 3 * (P + static.N)


def du_bounds(static, u_prev):
    """Interval for ``du(k)`` implied by the first constrained sample."""
    lo = static.u_min - u_prev
    hi = static.u_max - u_prev
    if static.du_min is not None:
        lo = jnp.maximum(lo, static.du_min)
    if static.du_max is not None:
        hi = jnp.minimum(hi, static.du_max)
    return lo, hi


def row_bounds(static, u_prev, dtype):
    """``(l, h)`` of shape ``(P,)`` for the rows of :func:`qp_data`'s ``G``."""
    m = static.n_constrained
    one = jnp.ones((m,), dtype)
    lo = one * (static.u_min - u_prev)
    hi = one * (static.u_max - u_prev)
    if not static.has_rate_limits:
        return lo, hi
    d_lo = -jnp.inf if static.du_min is None else static.du_min
    d_hi = jnp.inf if static.du_max is None else static.du_max
    lo = lo.at[0].set(jnp.maximum(lo[0], d_lo))
    hi = hi.at[0].set(jnp.minimum(hi[0], d_hi))
    r = jnp.ones((m - 1,), dtype)
    return jnp.concatenate([lo, r * d_lo]), jnp.concatenate([hi, r * d_hi])


def _masked_solve(H, rhs, active):
    """Solve ``H_AA x_A = rhs_A`` with ``x = 0`` off the active set ``A`` (``H`` SPD on ``A``).

    Unrolled Cholesky on the masked matrix (identity off ``A``), written with
    scalar arithmetic so it vectorises over a batch.
    """
    P = H.shape[0]
    act = active
    S = [[jnp.where(act[i] & act[j], H[i, j], jnp.where(i == j, 1.0, 0.0).astype(H.dtype))
          for j in range(P)] for i in range(P)]
    b = [jnp.where(act[i], rhs[i], 0.0) for i in range(P)]
    L = [[None] * P for _ in range(P)]
    for j in range(P):
        s = S[j][j]
        for k in range(j):
            s = s - L[j][k] * L[j][k]
        d = jnp.sqrt(jnp.maximum(s, jnp.finfo(H.dtype).tiny))
        L[j][j] = d
        for i in range(j + 1, P):
            t = S[i][j]
            for k in range(j):
                t = t - L[i][k] * L[j][k]
            L[i][j] = t / d
    y = [None] * P
    for i in range(P):
        t = b[i]
        for k in range(i):
            t = t - L[i][k] * y[k]
        y[i] = t / L[i][i]
    x = [None] * P
    for i in reversed(range(P)):
        t = y[i]
        for k in range(i + 1, P):
            t = t - L[k][i] * x[k]
        x[i] = t / L[i][i]
    return jnp.stack(x)


class _ASState(NamedTuple):
    eta: object     # (N,) current feasible iterate
    side: object    # (P,) int8: +1 upper bound in W, -1 lower bound in W, 0 not in W
    done: object    # () bool: KKT conditions hold at eta
    it: object      # () int32


def _active_set(qd: QPData, eta_u, l, h, max_iter: int):
    """The primal active-set search. Returns the final ``_ASState``."""
    G, W, H = qd.G, qd.W, qd.H
    dtype = eta_u.dtype
    P, N = G.shape
    Geta_u = G @ eta_u
    tol = 1e-9 * (1.0 + jnp.max(jnp.abs(jnp.where(jnp.isfinite(h), h, 0.0)))
                  + jnp.max(jnp.abs(jnp.where(jnp.isfinite(l), l, 0.0))))
    idx = jnp.arange(P)

    def cond(s):
        return (~s.done) & (s.it < max_iter)

    eps = 64.0 * jnp.finfo(dtype).eps
    G_abs = jnp.abs(G)

    def body(s):
        active = s.side != 0
        b = jnp.where(s.side > 0, h, jnp.where(s.side < 0, l, 0.0))
        lam = _masked_solve(H, Geta_u - b, active)
        eta_w = eta_u - W @ lam
        p = eta_w - s.eta
        Geta = G @ s.eta
        Gp = G @ p
        # A row can block only if the step moves towards it by more than round-off, and only
        # while fewer than N rows are in W (N independent active rows fix eta: a vertex).
        moving = jnp.abs(Gp) > eps * (G_abs @ jnp.abs(p) + G_abs @ jnp.abs(s.eta))
        room = jnp.sum(active) < N
        up = (~active) & room & moving & (Gp > 0) & jnp.isfinite(h)
        dn = (~active) & room & moving & (Gp < 0) & jnp.isfinite(l)
        a_up = jnp.where(up, (h - Geta) / jnp.where(up, Gp, 1.0), jnp.inf)
        a_dn = jnp.where(dn, (l - Geta) / jnp.where(dn, Gp, 1.0), jnp.inf)
        a_row = jnp.maximum(jnp.minimum(a_up, a_dn), 0.0)
        j_block = jnp.argmin(a_row)
        alpha = a_row[j_block]
        blocked = alpha < 1.0
        # Not blocked: eta_w is reached; check the multipliers' signs.
        signed = jnp.where(active, s.side.astype(dtype) * lam, jnp.inf)
        j_drop = jnp.argmin(signed)
        optimal = signed[j_drop] >= -tol * (1.0 + jnp.max(jnp.abs(lam)))
        eta = jnp.where(blocked, s.eta + alpha * p, eta_w)
        side_add = jnp.where(idx == j_block, jnp.where(Gp[j_block] > 0, 1, -1).astype(s.side.dtype), s.side)
        side_drop = jnp.where(idx == j_drop, jnp.zeros_like(s.side), s.side)
        side = jnp.where(blocked, side_add, jnp.where(optimal, s.side, side_drop))
        # A non-finite solve (a numerically singular working set) ends the search at the last
        # feasible iterate, flagged as not optimal.
        ok = jnp.all(jnp.isfinite(eta_w))
        return _ASState(jnp.where(ok, eta, s.eta), jnp.where(ok, side, s.side),
                        ok & (~blocked) & optimal, jnp.where(ok, s.it + 1, max_iter))

    # Most samples are unconstrained: then eta_u is optimal and the loop runs no iteration.
    feasible = jnp.all((Geta_u <= h) & (Geta_u >= l))
    init = _ASState(jnp.where(feasible, eta_u, jnp.zeros((N,), dtype)), jnp.zeros((P,), jnp.int8),
                    feasible, jnp.asarray(0, jnp.int32))
    return jax.lax.while_loop(cond, body, init)


def _kkt(qd: QPData, eta_u, l, h, side):
    """``(eta, lambda)`` of the equality-constrained problem on the working set ``side``."""
    active = side != 0
    b = jnp.where(side > 0, h, jnp.where(side < 0, l, 0.0))
    lam = _masked_solve(qd.H, qd.G @ eta_u - b, active)
    return eta_u - qd.W @ lam, lam


@functools.partial(jax.custom_jvp, nondiff_argnums=(4,))
def _eta(qd: QPData, eta_u, l, h, max_iter: int):
    return _active_set(qd, eta_u, l, h, max_iter).eta


@_eta.defjvp
def _eta_jvp(max_iter, primals, tangents):
    # Implicit differentiation of the KKT conditions on the active set the search found:
    # the derivative of the closed-form solution with the working set held fixed. Only
    # this rule pays for the extra solve; the forward pass returns the search's iterate.
    qd, eta_u, l, h = primals
    s = _active_set(qd, eta_u, l, h, max_iter)
    (_, _), (d_eta, _) = jax.jvp(lambda *a: _kkt(*a, s.side), primals, tangents)
    return s.eta, jnp.where(s.done, d_eta, jnp.zeros_like(d_eta))


def solve_eta(qd: QPData, eta_u, l, h, max_iter: int):
    """Constrained optimum ``eta``, differentiable (forward and reverse mode).

    Returns ``(eta, state, lambda)``; ``state`` (working set ``side``, ``done``,
    iteration count) and the multipliers are for tests and diagnostics and carry no
    gradient.
    """
    eta = _eta(qd, eta_u, l, h, max_iter)
    sg = jax.lax.stop_gradient
    s = _active_set(*map(sg, (qd, eta_u, l, h)), max_iter)
    _, lam = _kkt(*map(sg, (qd, eta_u, l, h)), s.side)
    return eta, s, lam


def constrained_du(design, static, xs, u_prev):
    """``du(k) = L(0)^T eta`` for the constrained optimum ``eta`` at state ``xs`` (a tuple)."""
    lo, hi = du_bounds(static, u_prev)
    if static.n_constrained == 1:
        # Amplitude and rate bounds both act on L(0)^T eta: the clip is the exact optimum.
        du_unc = -dot(design.K_mpc, xs)
        return jnp.clip(du_unc, lo, hi)
    qd = design.qp
    eta_u = -jnp.stack(matvec(design.K_eta, xs))
    l, h = row_bounds(static, u_prev, eta_u.dtype)
    eta = _eta(qd, eta_u, l, h, default_iterations(static))
    du = design.L0 @ eta
    # Safeguard: hold the input if anything went non-finite, and never leave the limits.
    return jnp.clip(jnp.where(jnp.isfinite(du), du, 0.0), lo, hi)
