"""The input-constrained problem of eq. (26), solved exactly inside the traced loop.

Problem at each sample (``eta`` has ``N`` entries, ``m = n_constrained``)::

    minimise    1/2 eta^T Omega eta + eta^T Psi xs
    subject to  u_min - u(k-1) <= M eta   <= u_max - u(k-1)     (m rows, eq. 26)
                du_min         <= Mdu eta <= du_max              (m rows, if rate limits are set)

``m = 1`` (with or without rate limits)
    Every constraint acts on ``L(0)^T eta``; the optimum is the unconstrained ``du``
    clipped to the intersection of the intervals, exactly.

``m > 1``
    The projection form and the dual active-set method (Goldfarb-Idnani) of
    :mod:`ngmpc_jax.dual_qp`, which specifies the algorithm, its constants and a NumPy
    reference; this module is the same algorithm with fixed shapes (``lax.while_loop``,
    at most ``mpc.qp_iterations`` steps, default ``3 (P + N)``), written so that it
    vectorises over a batch: one-hot row selection instead of gathers, an unrolled
    modified Gram-Schmidt over the ``N`` active slots. Samples whose unconstrained
    optimum is feasible (most) run no iteration.

    With at most 32 active sets (``n_constrained`` 2 or 3 without rate limits: 27 or fewer) and no
    ``mpc.qp_iterations``, the rollout tests them all instead (:mod:`ngmpc_jax.qp_enum`) and
    searches only for the instances that leaves; the optimum is unique, so both give it.

Exactness and gradients
    The returned ``z`` is the projection of ``z_u`` onto the affine hull of the final
    active set, recomputed from the data (polished), so it does not carry the search's
    round-off. The derivative is a ``custom_jvp`` rule: the derivative of that projection
    with the active set held fixed, which is the implicit-function derivative of the KKT
    conditions at a non-degenerate solution (forward and reverse mode). A search cut off
    by the iteration limit returns its polished last iterate with a zero derivative.

Safeguard
    The returned ``du`` is non-finite -> 0, then clipped to the first sample's interval;
    the controller clips ``u`` itself to ``[u_min, u_max]`` (:mod:`ngmpc_jax.controller`).
"""

from __future__ import annotations

from . import _x64  # noqa: F401  (float64 on)

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.linalg import solve_triangular

from . import dual_qp, sharding
from .qp_enum import check_row, enum_data, enumerate_active_set, enumerates, row_tests
from ._soa import dot, matvec, unfoldable_one

__all__ = ["QPData", "qp_data", "constrained_du", "du_bounds", "solve", "solve_batch", "LANES", "CHUNK", "SearchState",
           "row_bounds", "default_iterations", "n_rows"]


class QPData(NamedTuple):
    """Design-time QP quantities for one parameter set (independent of the state).

    ``G (P, N)`` constrained rows; ``T (N, N)`` with ``eta = T z``; ``Kz (N, n+1)`` with
    ``z_u = -Kz xs``; ``Ghat (P, N)`` the normalised rows of ``G T`` and ``nu (P,)`` their
    norms (0: a row that bounds nothing); ``c (N,)`` with ``du = c . z``. See
    :mod:`ngmpc_jax.dual_qp`.
    """

    G: object
    T: object
    Kz: object
    Ghat: object
    nu: object
    c: object
    enum: object = None   # qp_enum.EnumData, or None where the rollout runs the search (qp_enum.enumerates)


def qp_data(Omega, Psi, L0, M, Mdu, static) -> QPData:
    """The projection form of :mod:`ngmpc_jax.dual_qp` (traced, differentiable)."""
    G = dual_qp.stack_rows(M, Mdu, static.has_rate_limits, jnp)
    Lc = jnp.linalg.cholesky(Omega)
    N = Omega.shape[0]
    T = solve_triangular(Lc, jnp.eye(N, dtype=Omega.dtype), lower=True).T
    Kz = solve_triangular(Lc, Psi, lower=True)
    A = G @ T
    nu2 = jnp.sum(A * A, axis=1)
    live = nu2 > jnp.finfo(A.dtype).tiny
    nu_safe = jnp.sqrt(jnp.where(live, nu2, 1.0))
    Ghat = jnp.where(live[:, None], A / nu_safe[:, None], 0.0)
    P = G.shape[0]
    return QPData(G, T, Kz, Ghat, jnp.where(live, nu_safe, 0.0), T.T @ L0,
                  enum_data(Ghat) if enumerates(P, N, static) else None)


def n_rows(static) -> int:
    return dual_qp.n_rows(static.n_constrained, static.has_rate_limits)


def default_iterations(static) -> int:
    return static.qp_iterations or dual_qp.default_iterations(static.n_constrained, static.N, static.has_rate_limits)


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


class SearchState(NamedTuple):
    z: object       # (N,) current iterate
    slots: object   # (N,) int32: active one-sided constraint per slot, -1 if free
    u: object       # (N,) multipliers of the slots
    p: object       # () int32: the constraint being added, -1 if none
    u_p: object     # () its multiplier
    it: object      # () int32 steps taken
    status: object  # () int32: 0 searching, 1 optimal, 2 cut off (iteration limit)
    skip: object    # (2P,) bool: constraints the active set implies (set aside until it changes)

    @property
    def done(self):
        return self.status == 1


class _Cons(NamedTuple):
    """The ``2P`` one-sided constraints of a sample (see :mod:`ngmpc_jax.dual_qp`)."""

    sign: object
    b: object       # normalised bounds (0 where invalid)
    absb: object    # |bound| in counts (0 where invalid)
    valid: object
    nu2: object


def _constraints(qd: QPData, l, h) -> _Cons:
    nu = qd.nu
    live = nu > 0
    nun = jnp.where(live, nu, 1.0)
    fh, fl = jnp.isfinite(h), jnp.isfinite(l)
    h0, l0 = jnp.where(fh, h, 0.0), jnp.where(fl, l, 0.0)
    valid = jnp.concatenate([live & fh, live & fl])
    b = jnp.where(valid, jnp.concatenate([h0 / nun, -l0 / nun]), 0.0)
    absb = jnp.where(valid, jnp.abs(jnp.concatenate([h0, l0])), 0.0)
    P = nu.shape[0]
    sign = jnp.concatenate([jnp.ones((P,), nu.dtype), -jnp.ones((P,), nu.dtype)])
    return _Cons(sign, b, absb, valid, jnp.concatenate([nu, nu]))


def _mv(M, x):
    """``M @ x`` for a ``(P, N)`` matrix as explicit multiply-adds over ``N`` (elementwise over ``P``).

    Written out so that the summation order is fixed: under ``vmap`` XLA would otherwise pick
    a batched matrix product whose blocking, and so whose rounding, depends on the batch size.
    """
    acc = M[:, 0] * x[0]
    for k in range(1, x.shape[0]):
        acc = acc + M[:, k] * x[k]
    return acc


def _dot(a, b):
    acc = a[0] * b[0]
    for k in range(1, a.shape[0]):
        acc = acc + a[k] * b[k]
    return acc


PICK_UNROLL = 12
"""Rows up to which :func:`_pick` is written out as adds. Unrolled for every row count, the
solver at N 3, n_constrained 20 with rate limits (78 one-sided rows) compiled in 19.2 s against
11.5 s (2026-12-23); the rollouts this targets (n_constrained 3, 6 or 10 rows) stay below it."""


def _pick(mask, rows):
    """``sum_r where(mask[r], rows[r], 0)`` for a one-hot ``mask (R,)`` and ``rows (R, ...)``: the
    picked row (or zeros), exactly (a sum of zeros and at most one entry, so any order gives the
    same bits; the accumulator starts at +0 as ``jnp.sum``'s does).

    Written out as elementwise adds rather than ``jnp.sum(..., axis=0)``: under ``vmap`` that is a
    reduction over a short inner axis of a ``(B, R, ...)`` array, which XLA's CPU backend hands to
    a library (YNNPACK) fusion that took 190-280 us a call at B 8200 (a third of the rollout's time
    at ``n_constrained = 3``), where these adds fuse into the search's elementwise kernels.
    """
    if rows.shape[0] > PICK_UNROLL:  # long: the unrolled adds cost more compile time than the library call saves
        sel = mask.reshape(mask.shape + (1,) * (rows.ndim - 1))
        return jnp.sum(jnp.where(sel, rows, jnp.zeros((), rows.dtype)), axis=0)
    acc = jnp.zeros(rows.shape[1:], rows.dtype)
    for r in range(rows.shape[0]):
        acc = acc + jnp.where(mask[r], rows[r], jnp.zeros((), rows.dtype))
    return acc


def _violations(qd: QPData, cons: _Cons, z, z_u):
    """Normalised violations ``s (2P,)``, in counts ``v``, and the tolerances ``tau``."""
    Gz = _mv(qd.Ghat, z)
    mag = _mv(jnp.abs(qd.Ghat), jnp.abs(z) + jnp.abs(z_u))
    s = cons.sign * jnp.concatenate([Gz, Gz]) - cons.b
    eps = jnp.finfo(z.dtype).eps
    tau = dual_qp.TOL_FACTOR * eps * (cons.nu2 * jnp.concatenate([mag, mag]) + cons.absb)
    return s, cons.nu2 * s, tau


def _slot_normals(qd: QPData, cons: _Cons, slots):
    """``(N slots, N)`` normals of the active slots (zero rows for free slots), by one-hot products."""
    P = qd.nu.shape[0]
    j = jnp.where(slots >= 0, slots, 0)
    row = jnp.where(j >= P, j - P, j)
    sgn = jnp.where(j >= P, -1.0, 1.0).astype(qd.Ghat.dtype)
    out = []
    for i in range(slots.shape[0]):
        pick = (row[i] == jnp.arange(P, dtype=jnp.int32)) & (slots[i] >= 0)
        # exact: a sum of zeros and one entry per column
        out.append(sgn[i] * _pick(pick, qd.Ghat))
    return jnp.stack(out)


def _qr(normals, active):
    """Modified Gram-Schmidt, twice, in slot order: lists ``Q[i] (N,)`` and ``R[i][k]``."""
    S = normals.shape[0]
    dt = normals.dtype
    Q = []
    R = [[jnp.zeros((), dt) for _ in range(S)] for _ in range(S)]
    for i in range(S):
        v = normals[i]
        for _ in range(2):
            for j in range(i):
                c = _dot(Q[j], v)
                R[j][i] = R[j][i] + c
                v = v - c * Q[j]
        nrm2 = _dot(v, v)
        rii = jnp.sqrt(jnp.where(active[i], nrm2, 1.0))
        R[i][i] = rii
        Q.append(jnp.where(active[i], v / rii, 0.0))
    return Q, R


def _combine(w, Q):
    """``sum_i w[i] Q[i]`` in slot order."""
    acc = w[0] * Q[0]
    for i in range(1, len(Q)):
        acc = acc + w[i] * Q[i]
    return acc


def _back(R, w, active):
    S = len(w)
    x = [None] * S
    for i in reversed(range(S)):
        t = w[i]
        for k in range(i + 1, S):
            t = t - R[i][k] * x[k]
        x[i] = jnp.where(active[i], t / R[i][i], 0.0)
    return jnp.stack(x)


def _forward_t(R, b, active):
    S = len(b)
    x = [None] * S
    for i in range(S):
        t = b[i]
        for k in range(i):
            t = t - R[k][i] * x[k]
        x[i] = jnp.where(active[i], t / R[i][i], 0.0)
    return jnp.stack(x)


def _search(qd: QPData, z_u, l, h, max_iter: int) -> SearchState:
    """The dual active-set search of :mod:`ngmpc_jax.dual_qp`."""
    P, N = qd.Ghat.shape
    dt = z_u.dtype
    eps = jnp.finfo(dt).eps
    cons = _constraints(qd, l, h)
    idx = jnp.arange(2 * P, dtype=jnp.int32)
    slot_idx = jnp.arange(N, dtype=jnp.int32)

    def cond(s):
        return s.status == 0

    def body(s):
        sv, v, tau = _violations(qd, cons, s.z, z_u)
        in_act = jnp.any(s.slots[:, None] == idx[None, :], axis=0)
        cand = cons.valid & (~in_act) & (v > tau) & (~s.skip)
        need_pick = s.p < 0
        p_new = jnp.argmax(jnp.where(cand, sv, -jnp.inf)).astype(jnp.int32)
        none_left = need_pick & ~jnp.any(cand)
        p = jnp.where(need_pick, p_new, s.p)
        u_p = jnp.where(need_pick, jnp.zeros((), dt), s.u_p)
        cut = (~none_left) & (s.it >= max_iter)

        active = s.slots >= 0
        Q, R = _qr(_slot_normals(qd, cons, s.slots), active)
        n_p = _slot_normals(qd, cons, p[None])[0]
        w = jnp.stack([_dot(Q[i], n_p) for i in range(N)])
        d = n_p - _combine(w, Q)
        d = d - _combine(jnp.stack([_dot(Q[i], d) for i in range(N)]), Q)
        r = _back(R, w, active)
        pos = active & (r > 0)
        ratio = jnp.where(pos, s.u / jnp.where(pos, r, 1.0), jnp.inf)
        k = jnp.argmin(ratio).astype(jnp.int32)
        t1 = ratio[k]
        dd = _dot(d, d)
        indep = jnp.sqrt(dd) > dual_qp.DEP_FACTOR * eps
        s_p = _pick(idx == p, sv)
        t2 = jnp.where(indep, s_p / jnp.where(indep, dd, 1.0), jnp.inf)
        t = jnp.minimum(t1, t2)
        finite = jnp.isfinite(t)
        t0 = jnp.where(finite, t, 0.0)
        z = jnp.where(indep, s.z - t0 * d, s.z)
        u = jnp.where(active, s.u - t0 * r, 0.0)
        u_p = u_p + t0
        full = t2 <= t1
        free = jnp.argmax(~active).astype(jnp.int32)
        slots_full = jnp.where(slot_idx == free, p, s.slots)
        u_full = jnp.where(slot_idx == free, u_p, u)
        slots_part = jnp.where(slot_idx == k, -1, s.slots)
        u_part = jnp.where(slot_idx == k, 0.0, u)
        step = SearchState(z, jnp.where(full, slots_full, slots_part).astype(jnp.int32), jnp.where(full, u_full, u_part),
                           jnp.where(full, -1, p).astype(jnp.int32), jnp.where(full, 0.0, u_p), s.it + 1,
                           jnp.zeros((), jnp.int32), jnp.zeros_like(s.skip))
        # Both steps infinite: n_p is a non-positive combination of the active normals, so the
        # active constraints imply it and its violation is round-off: set it aside.
        implied = s._replace(p=jnp.asarray(-1, jnp.int32), u_p=jnp.zeros((), dt), it=s.it + 1,
                             skip=s.skip | (idx == p))
        step = jax.tree.map(lambda a, b: jnp.where(finite, a, b), step, implied)
        stop = s._replace(status=jnp.where(none_left, 1, 2).astype(jnp.int32))
        return jax.tree.map(lambda a, b: jnp.where(none_left | cut, a, b), stop, step)

    feasible = _feasible(qd, z_u, l, h)   # the same first test as the loop around the search (_z)
    init = SearchState(z_u, -jnp.ones((N,), jnp.int32), jnp.zeros((N,), dt), jnp.asarray(-1, jnp.int32),
                       jnp.zeros((), dt), jnp.asarray(0, jnp.int32), jnp.where(feasible, 1, 0).astype(jnp.int32),
                       jnp.zeros((2 * P,), bool))
    return jax.lax.while_loop(cond, body, init)


def _polish(qd: QPData, z_u, l, h, slots):
    """Projection of ``z_u`` onto the affine hull of the active slots (differentiable)."""
    cons = _constraints(qd, l, h)
    N = z_u.shape[0]
    active = slots >= 0
    Q, R = _qr(_slot_normals(qd, cons, slots), active)
    P2 = cons.b.shape[0]
    j = jnp.where(active, slots, 0)
    bs = jnp.stack([_pick(j[i] == jnp.arange(P2, dtype=jnp.int32), cons.b) for i in range(N)])
    y = _forward_t(R, jnp.where(active, bs, 0.0), active)
    return z_u - _combine(jnp.stack([_dot(Q[i], z_u) for i in range(N)]), Q) + _combine(y, Q)


def _active_slots(qd: QPData, z_u, l, h, max_iter: int):
    """``(slots, status)`` of the optimum's active set: enumerated where :func:`enumerates`, with
    the search for the instances the enumeration leaves (run only if some instance of the batch
    needs it); else the search's."""
    if qd.enum is None:
        s = _search(qd, z_u, l, h, max_iter)
        return s.slots, s.status

    slots, found = enumerate_active_set(qd, z_u, l, h)

    def body(c):
        # z_u read through the carry, times a one XLA cannot fold, or XLA hoists the search
        s = _search(qd, c[3] * unfoldable_one(c[2], z_u.dtype), l, h, max_iter)
        return jnp.zeros((), bool), s.slots, s.status, c[3]

    init = (~found, slots, jnp.ones((), jnp.int32), z_u)
    _, slots, status, _ = jax.lax.while_loop(lambda c: c[0], body, init)
    return slots, status


def _feasible(qd: QPData, z_u, l, h):
    """True if ``z_u`` violates no valid constraint beyond its tolerance: the search's first
    test (:func:`_violations` at ``z = z_u``), row by row on scalars (:func:`qp_enum.row_tests`),
    so that under ``vmap`` it is elementwise work on ``(B,)`` arrays rather than on ``(B, 2P)`` ones."""
    g, bound = row_tests(qd, z_u, l, h)
    ok, worst = jnp.ones((), bool), jnp.zeros((), z_u.dtype)
    for j in range(qd.Ghat.shape[0]):
        ok, worst = check_row(qd, bound, j, g[j], ok, worst)
    return ok


@functools.partial(jax.custom_jvp, nondiff_argnums=(4,))
def _z(qd: QPData, z_u, l, h, max_iter: int):
    """``(z, status)``: the polished optimum and the search's status (1 optimal, 2 cut off) as a
    float, which carries a zero tangent.

    The search and the projection run inside a loop that runs at most once, and only if
    ``z_u`` is infeasible: under ``vmap`` its predicate is "some scenario is", so at the samples
    where every scenario's unconstrained optimum is feasible (most) none of the search's setup
    runs either. The body reads ``z_u``, ``l`` and ``h`` through the carry (times a one XLA
    cannot fold), or XLA hoists what they alone feed out of the loop, to run at every sample.
    """
    def body(c):
        one = unfoldable_one(c[1][0], z_u.dtype)
        zi, li, hi = z_u * one, l * one, h * one   # l, h too: their bounds' arithmetic stays in here
        slots, status = _active_slots(qd, zi, li, hi, max_iter)
        return jnp.zeros((), bool), _polish(qd, zi, li, hi, slots), status.astype(z_u.dtype)

    init = (~_feasible(qd, z_u, l, h), z_u, jnp.ones((), z_u.dtype))
    _, z, status = jax.lax.while_loop(lambda c: c[0], body, init)
    return z, status


@_z.defjvp
def _z_jvp(max_iter, primals, tangents):
    slots, st = _active_slots(*map(jax.lax.stop_gradient, primals), max_iter)
    z, dz = jax.jvp(lambda *a: _polish(*a, slots), primals, tangents)
    status = st.astype(z.dtype)
    return (z, status), (jnp.where(st == 1, dz, jnp.zeros_like(dz)), jnp.zeros_like(status))


def solve(qd: QPData, z_u, l, h, max_iter: int):
    """Constrained optimum ``z`` (differentiable; the rollout's, enumerated where it is) and the
    search's final state (no gradient), whose multipliers of the normalised constraints are in
    ``state.u``. ``eta = T z``."""
    z, _ = _z(qd, z_u, l, h, max_iter)
    s = _search(*map(jax.lax.stop_gradient, (qd, z_u, l, h)), max_iter)
    return z, s


LANES = 8  # one AVX-512 vector of float64 (closed_loop.LANES: the rollout pads its scenario axis to a multiple)
CHUNK = 256  # instances per compiled call of solve_batch


@functools.partial(jax.jit, static_argnums=4)
def _solve_lanes(qd, z_u, l, h, max_iter):
    return jax.vmap(lambda *a: solve(*a, max_iter))(qd, z_u, l, h)


def solve_batch(qd: QPData, z_u, l, h, max_iter: int):
    """:func:`solve` over a leading batch axis of every argument, in compiled chunks of :data:`CHUNK`.

    The answer for an instance does not depend on the batch it comes in, bit for bit: the
    batch is padded with copies of its last instance to a multiple of :data:`CHUNK` and every
    chunk runs the same compiled program. XLA's CPU fusion depends on the array sizes (at 2008
    instances it fuses a multiply into a reduction that it leaves apart at 512), and LLVM then
    contracts a different set of multiply-adds into FMA instructions (round-off of 1e-12
    relative; see docs/qp.md), so one program for every batch size is what makes it hold.
    """
    B = z_u.shape[0]
    if B == 0:   # nothing to pad with: the shapes of one chunk's answer, cut to none
        out = jax.eval_shape(lambda *a: _solve_lanes(*a, max_iter), *jax.tree.map(
            lambda a: jax.ShapeDtypeStruct((CHUNK,) + a.shape[1:], a.dtype), (qd, z_u, l, h)))
        return jax.tree.map(lambda a: jnp.zeros((0,) + a.shape[1:], a.dtype), out)
    args = sharding.pad_batch((qd, z_u, l, h), (-B) % CHUNK)
    parts = [_solve_lanes(*jax.tree.map(lambda a: a[i:i + CHUNK], args), max_iter)
             for i in range(0, B, CHUNK)]
    return jax.tree.map(lambda *a: jnp.concatenate(a)[:B], *parts)


def constrained_du(design, static, xs, u_prev):
    """``(du, cut)``: ``du(k)`` of the constrained optimum at state ``xs`` (a tuple), and whether
    the search stopped at its iteration limit (always False for ``n_constrained = 1``)."""
    lo, hi = du_bounds(static, u_prev)
    if static.n_constrained == 1:
        # Amplitude and rate bounds both act on L(0)^T eta: the clip is the exact optimum.
        du_unc = -dot(design.K_mpc, xs)
        return jnp.clip(jnp.where(jnp.isfinite(du_unc), du_unc, 0.0), lo, hi), jnp.zeros((), bool)
    qd = design.qp
    z_u = -jnp.stack(matvec(qd.Kz, xs))
    l, h = row_bounds(static, u_prev, z_u.dtype)
    z, status = _z(qd, z_u, l, h, default_iterations(static))
    du = _dot(qd.c, z)
    # Safeguard: hold the input if anything went non-finite, and never leave the first sample's interval.
    return jnp.clip(jnp.where(jnp.isfinite(du), du, 0.0), lo, hi), status != 1
