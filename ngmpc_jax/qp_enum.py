"""The QP's active set by enumeration, where there are few (:data:`ENUM_MAX_SETS`): the
rollout's path for ``n_constrained`` 2 or 3 without rate limits, among others
(:mod:`ngmpc_jax.qp` runs the search elsewhere, and for the instances this leaves).

The problem is :mod:`ngmpc_jax.qp`'s projection form: ``z`` the projection of ``z_u`` onto
``l / nu <= Ghat z <= h / nu`` (``P`` rows). Its optimum is unique; its active set is one of at
most ``N`` rows, each at one side. :func:`enum_data` tabulates per design what testing a set
needs, and :func:`enumerate_active_set` tests them all, branch-free.
"""

from __future__ import annotations

from . import _x64  # noqa: F401  (float64 on)

import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import dual_qp
from ._soa import computed_once

__all__ = ["EnumData", "ENUM_MAX_SETS", "ENUM_PIVOT", "enumerates", "enum_data", "enumerate_active_set", "row_tests",
           "check_row"]


class EnumData(NamedTuple):
    """Per row subset ``S`` of :func:`_row_subsets` (no gradient; used only to pick the active set):
    ``Kinv (|S|, |S|)`` the inverse Gram matrix of ``Ghat[S]``, ``C (P - |S|, |S|)`` the map from a
    move along ``Ghat[S]``'s hull to the other rows' values, ``ok ()`` 1.0 if ``Ghat[S]``'s rows
    are independent enough to project onto (the smallest Cholesky pivot above :data:`ENUM_PIVOT`), else 0.0."""

    Kinv: tuple
    C: tuple
    ok: tuple


ENUM_MAX_SETS = 32
"""Active sets (rows times sides) up to which the rollout enumerates them instead of searching:
27 for ``n_constrained = 3`` without rate limits at ``N >= 3`` (19 at N 2, 7 at N 1), 9 for 2;
27 for ``n_constrained = 2`` with rate limits (3 rows) at ``N >= 3``; at ``N = 1``, up to 15
rows. Above it (rate limits with ``n_constrained >= 3``, longer constrained horizons) and
wherever ``mpc.qp_iterations`` is set (the real-time loop's cut-off must then be reproduced),
the rollout runs the search."""

ENUM_PIVOT = 1e-6
"""Smallest Cholesky pivot of a row subset's Gram matrix (unit rows) that the enumeration projects
onto; a nearly dependent subset is left to the search."""


def _row_subsets(P: int, N: int):
    """Row subsets of at most ``N`` rows, by size then lexicographically (static)."""
    return [S for q in range(min(P, N) + 1) for S in itertools.combinations(range(P), q)]


def _active_sets(P: int, N: int):
    """``(subset index, rows, sides)`` of every active set, sides ``+1`` (upper) or ``-1``, smallest first."""
    return [(i, S, sides) for i, S in enumerate(_row_subsets(P, N)) for sides in itertools.product((1, -1), repeat=len(S))]


def enumerates(P: int, N: int, static) -> bool:
    """Whether the rollout's QP enumerates its active sets (:data:`ENUM_MAX_SETS`)."""
    return not static.qp_iterations and len(_active_sets(P, N)) <= ENUM_MAX_SETS


def enum_data(Ghat) -> EnumData:
    """The tables of :class:`EnumData` for the normalised rows ``Ghat (P, N)`` (traced; no gradient)."""
    Ghat = jax.lax.stop_gradient(Ghat)
    P, N = Ghat.shape
    Kinv, C, ok = [], [], []
    for S in _row_subsets(P, N):
        q = len(S)
        if q == 0:   # the empty set: nothing to store (None adds no zero-size leaf to the design)
            Kinv.append(None)
            C.append(None)
            ok.append(None)
            continue
        GS = Ghat[jnp.asarray(S)]
        K = GS @ GS.T
        piv = jnp.diagonal(jnp.linalg.cholesky(K))
        good = jnp.all(piv > ENUM_PIVOT)   # NaN (a dead row, a dependent subset): False
        Ki = jnp.where(good, jnp.linalg.inv(jnp.where(good, K, jnp.eye(q, dtype=K.dtype))), 0.0)
        rest = [j for j in range(P) if j not in S]
        C.append(jnp.where(good, Ghat[jnp.asarray(rest, jnp.int32)] @ GS.T @ Ki, 0.0) if rest else None)
        Kinv.append(Ki)
        ok.append(jnp.where(good, 1.0, 0.0).astype(Ghat.dtype))   # a float: designs are cast leaf by leaf
    return EnumData(tuple(Kinv), tuple(C), tuple(ok))


def row_tests(qd, z_u, l, h):
    """``(g, bound)``: the rows' values ``g[i] = Ghat[i] . z_u`` and, for ``(row, side)`` (side
    ``+1`` upper, ``-1`` lower), ``(normalised bound, valid, tolerance in counts)`` with the
    search's tolerance (:func:`ngmpc_jax.qp._violations` with ``|z| + |z_u|`` taken as
    ``2 |z_u|``); written out on scalars, so that under ``vmap`` it is elementwise work on
    ``(B,)`` arrays. Shared by the enumeration and the loop's first test (``qp._feasible``)."""
    P, N = qd.Ghat.shape
    eps = jnp.finfo(z_u.dtype).eps
    zs = [z_u[k] for k in range(N)]
    az = [jnp.abs(x) + jnp.abs(x) for x in zs]
    g, bound = [], {}
    for i in range(P):
        gi = qd.Ghat[i, 0] * zs[0]
        mag = jnp.abs(qd.Ghat[i, 0]) * az[0]
        for k in range(1, N):
            gi = gi + qd.Ghat[i, k] * zs[k]
            mag = mag + jnp.abs(qd.Ghat[i, k]) * az[k]
        g.append(gi)
        nu = qd.nu[i]
        live = nu > 0
        nun = jnp.where(live, nu, 1.0)
        for side, raw in ((1, h[i]), (-1, l[i])):
            fin = jnp.isfinite(raw)
            b0 = jnp.where(fin, raw, 0.0)
            bound[i, side] = (b0 / nun, live & fin, dual_qp.TOL_FACTOR * eps * (nu * mag + jnp.abs(b0)))
    return g, bound


def check_row(qd, bound, j, gj, ok, worst):
    """``ok`` with row ``j`` at value ``gj`` violating neither bound beyond its tolerance, and the
    largest violation in counts so far (``worst``)."""
    for side in (1, -1):
        b, valid, tau = bound[j, side]
        v = qd.nu[j] * (side * (gj - b))
        ok = ok & ~(valid & (v > tau))
        worst = jnp.where(valid & (v > worst), v, worst)   # NaN: ignored, as by the test above
    return ok, worst


def enumerate_active_set(qd, z_u, l, h):
    """``(slots, found)``: the active set of the optimum, found by testing every active set of
    :func:`_active_sets` for the KKT conditions (of those that pass, the one whose violation of
    the other rows is least; ties to the smallest).

    For rows ``S`` at sides ``sigma``: the projection of ``z_u`` onto their hull moves the rows'
    values ``g = Ghat z_u`` by ``delta = c_S - g_S`` on ``S`` and by ``C_S delta`` elsewhere, and
    the multipliers are ``mu = -Kinv_S delta``. The set is the optimum's if every ``sigma_i mu_i
    >= 0`` and no other row violates a bound beyond the search's tolerance (:func:`row_tests`).
    Branch-free scalar arithmetic, so that under
    ``vmap`` it is a few hundred elementwise operations on ``(B,)`` arrays, where the search takes
    about 1100 a pass and one pass per constraint it adds. Not found (a nearly dependent subset,
    a tie that round-off decides against every set): the caller runs the search.
    """
    E = qd.enum
    P, N = qd.Ghat.shape
    dt = z_u.dtype
    g, bound = row_tests(qd, z_u, l, h)
    oks, worsts, slots = [], [], []
    for si, S, sides in _active_sets(P, N):
        ok = jnp.ones((), bool) if E.ok[si] is None else E.ok[si] > 0
        delta = []
        for r, side in zip(S, sides):
            b, valid, _ = bound[r, side]
            ok = ok & valid
            delta.append(b - g[r])
        q = len(S)
        for a in range(q):   # sigma_a mu_a >= 0, mu = -Kinv delta
            kd = E.Kinv[si][a, 0] * delta[0]
            for b_ in range(1, q):
                kd = kd + E.Kinv[si][a, b_] * delta[b_]
            ok = ok & (sides[a] * kd <= 0)
        worst = jnp.zeros((), dt)
        for t, j in enumerate(j for j in range(P) if j not in S):
            gj = g[j]
            for a in range(q):
                gj = gj + E.C[si][t, a] * delta[a]
            ok, worst = check_row(qd, bound, j, gj, ok, worst)
        oks.append(ok)
        worsts.append(worst)
        slots.append([r if side > 0 else r + P for r, side in zip(S, sides)] + [-1] * (N - q))
    # Of the sets that pass, the first of those that violate the other rows least: sets within
    # the tolerance of each other (nearly parallel rows; two rows of nearly equal norm at N = 1
    # in float32 gave 0.2 counts for the first that passed) come out as the search's, which adds
    # the most violated row. The choice is a rank from the end (0: none) in a float, a max over
    # the sets (no chain from set to set), computed once: every slot and the caller read it, and
    # without that XLA's fusion recomputed the whole enumeration in each of their kernels (8x slower).
    n = len(oks)
    best = jnp.asarray(jnp.inf, dt)
    for ok, worst in zip(oks, worsts):
        best = jnp.where(ok & (worst < best), worst, best)
    rank = jnp.zeros((), dt)
    for a, (ok, worst) in enumerate(zip(oks, worsts)):
        rank = jnp.maximum(rank, jnp.where(ok & (worst <= best), jnp.asarray(n - a, dt), jnp.zeros((), dt)))
    (rank,) = computed_once(rank)
    out = []
    for i in range(N):
        acc = jnp.zeros((), jnp.int32)
        for a, sl in enumerate(slots):
            if sl[i] >= 0:   # free slots stay -1
                acc = acc + jnp.where(rank == n - a, sl[i] + 1, 0).astype(jnp.int32)
        out.append(acc - 1)
    return jnp.stack(out), rank > 0
