"""Stability of the nominal linear loop: closed-loop matrix, spectral radius, k_nl bound.

Away from the input limits the loop is linear once ``k_nl`` is frozen at a
constant ``g`` (the law of eq. 30 with ``k_nl(e) = g``). In the coordinates
``z = [xp (n); xhat (n+1); u(k-1) (1)]`` (``r = 0``; the reference only shifts
the equilibrium)::

    du(k)    = -K_g xhat(k),          K_g = K_mpc with its last entry times g
    u(k)     = u(k-1) + du(k)
    xp(k+1)  = Ap xp(k) + Bp u(k)
    xhat(k+1)= A xhat(k) + B du(k) + K_obs (Cp xp(k) - C xhat(k))

so ``z(k+1) = Acl(g) z(k)`` with ``Acl`` of size ``2n + 2``. The linearisation
of NG-CMPC at the set-point has ``g = k_nl(0) = 1`` (``d(k_nl(e) e)/de = 1`` at
``e = 0``); the gain ranges over the sector ``[1, k_nl(e_max)]`` (eq. 29).

By the separation principle, ``eig(Acl(g)) = eig(A - B K_g) U eig(A - K_obs C)``
when the design model equals the plant, so the ``k_nl`` bound does not depend
on the observer poles (as long as they are inside the unit disk).
"""

from __future__ import annotations

from . import _x64  # noqa: F401  (float64 on)

import contextlib

import jax
import jax.numpy as jnp
import numpy as np

from . import design_np

__all__ = ["closed_loop_matrix", "spectral_radius", "one_matrix_per_call", "knl_stability_bound", "tf_numerator", "controller_tf",
           "closed_loop_charpoly", "jury_stable", "perturbed_loop_stable"]


def closed_loop_matrix(plant, design, g=1.0):
    """``Acl(g)`` of shape ``(2n+2, 2n+2)`` (jax.numpy; differentiable): the one definition,
    :func:`ngmpc_jax.design_np.closed_loop_matrix`, on the traced design."""
    return design_np.closed_loop_matrix(plant.Ap, plant.Bp, plant.Cp, design.A, design.B, design.C, design.K_mpc,
                                        design.K_obs, g, xp=jnp)


@jax.custom_batching.sequential_vmap
def _eig_one(M):
    """``eig`` of ONE matrix; under ``vmap`` a loop of single-matrix calls (``lax.map``)."""
    return jnp.linalg.eig(M)


_ONE_AT_A_TIME = [False]


@contextlib.contextmanager
def one_matrix_per_call():
    """While a program is traced inside this, :func:`spectral_radius` calls LAPACK one matrix at
    a time, whatever ``vmap`` sits above.

    A batched ``geev`` splits its batch over XLA's intra-op thread pool and blocks until the pool
    has run it (``jax::ParallelBatchMap``). When every pool thread is itself such a caller, as in
    a batched evaluation sharded over two host devices on a 2-core CPU, no thread is left to run
    the work and the process hangs for good (gdb, 2026-12-22: both ``tf_XLAEigen`` threads in
    ``BlockingCounter::Wait`` under ``lapack_dgeev_ffi``). Single-matrix calls run inline.
    Outside it the batched call is kept: on one device it is the faster (1365 matrices of
    10 x 10: 25 ms batched, 70 ms one at a time, this project's 2-core VM).
    :func:`tuning.population.batched_loss` traces its sharded program inside this.
    """
    old = _ONE_AT_A_TIME[0]
    _ONE_AT_A_TIME[0] = True
    try:
        yield
    finally:
        _ONE_AT_A_TIME[0] = old


def _eig(M):
    """``eig`` of ``(..., n, n)``: batched, or one matrix per call inside :func:`one_matrix_per_call`."""
    if not _ONE_AT_A_TIME[0]:
        return jnp.linalg.eig(M)
    n = M.shape[-1]
    flat = jnp.reshape(M, (-1, n, n))
    w, V = jax.vmap(_eig_one)(flat)
    return jnp.reshape(w, M.shape[:-1]), jnp.reshape(V, M.shape)


@jax.custom_jvp
def spectral_radius(M):
    """``max |eig(M)|`` over the last two axes (``(..., n, n) -> (...)``); differentiable (the
    rule below). See :func:`one_matrix_per_call` for sharded programs on a CPU."""
    w, _ = _eig(M)
    return jnp.max(jnp.abs(w), axis=-1)


@spectral_radius.defjvp
def _spectral_radius_jvp(primals, tangents):
    # d lambda_i = (V^-1 dM V)_ii for a simple eigenvalue; d|lambda| = Re(conj(lambda) d lambda) / |lambda|.
    (M,), (dM,) = primals, tangents
    w, V = _eig(M)
    a = jnp.abs(w)
    i = jnp.argmax(a, axis=-1)
    vr = jnp.take_along_axis(V, i[..., None, None], axis=-1)[..., 0]                  # (..., n)
    vl = jnp.take_along_axis(jnp.linalg.inv(V), i[..., None, None], axis=-2)[..., 0, :]  # row i of V^-1
    lam = jnp.take_along_axis(w, i[..., None], axis=-1)[..., 0]
    dlam = jnp.einsum("...i,...ij,...j->...", vl, dM.astype(V.dtype), vr)
    r = jnp.abs(lam)
    dr = jnp.real(jnp.conj(lam) * dlam) / jnp.where(r > 0, r, 1.0)
    return r.astype(M.dtype), dr.astype(M.dtype)


def knl_stability_bound(plant, design, *, tol: float = 1e-3, g_max: float = 1e4) -> float:
    """Smallest constant ``g >= 1`` at which ``Acl(g)`` has spectral radius >= 1 (bracketing by
    doubling, then bisection to ``tol``; NumPy float64): :func:`ngmpc_jax.design_np.knl_stability_bound`
    on this design's arrays, the same search ``ngmpc verify`` runs. 1.0 if the loop is unstable
    at ``g = 1``, ``inf`` if it stays stable up to ``g_max``."""
    a = lambda x: np.asarray(x, np.float64)  # noqa: E731
    return design_np.knl_stability_bound(a(plant.Ap), a(plant.Bp), a(plant.Cp), a(design.A), a(design.B),
                                         a(design.C), a(design.K_mpc), a(design.K_obs), tol=tol, g_max=g_max)


# ----------------------------------------------------------------------------------------
# Transfer functions and the Jury test (NumPy, vectorised over plants)
# ----------------------------------------------------------------------------------------


def tf_numerator(A, B, C) -> np.ndarray:
    """Numerator ``b`` (descending powers, length n) of ``C (zI - A)^-1 B = b(z) / det(zI - A)``."""
    A, B, C = (np.asarray(x, np.float64) for x in (A, B, C))
    n = A.shape[0]
    a = np.poly(A)
    markov = [(C @ np.linalg.matrix_power(A, k) @ B).item() for k in range(n)]
    return np.array([sum(a[j] * markov[i - j] for j in range(i + 1)) for i in range(n)])


def controller_tf(design, g: float = 1.0):
    """The controller from ``y`` to ``u`` (``r = 0``, no limits, ``k_nl = g``) as ``(n_c, d_c)``.

    Controller state ``[xhat; u(k-1)]``: ``u(k) = u(k-1) - K_g xhat(k)`` and
    ``xhat(k+1) = A xhat + B du + K_obs (y - C xhat)``; ``d_c`` is monic of degree n+2,
    ``n_c`` has degree <= n+1 (descending powers, padded to length n+2).
    """
    A, B, C = (np.asarray(x, np.float64) for x in (design.A, design.B, design.C))
    Ko = np.asarray(design.K_obs, np.float64)
    K = np.asarray(design.K_mpc, np.float64).copy()
    K[-1] *= g
    na = A.shape[0]
    Ac = np.zeros((na + 1, na + 1))
    Ac[:na, :na] = A - np.outer(Ko, C[0]) - np.outer(B[:, 0], K)
    Ac[na, :na] = -K
    Ac[na, na] = 1.0
    Bc = np.concatenate([Ko, [0.0]]).reshape(-1, 1)
    Cc = np.concatenate([-K, [1.0]]).reshape(1, -1)
    return tf_numerator(Ac, Bc, Cc), np.poly(Ac)


def closed_loop_charpoly(b, a, n_c, d_c, delay=0):
    """Characteristic polynomials of plants ``b / (a z^delay)`` in positive feedback with ``n_c / d_c``.

    ``b (S, n)`` and ``a (S, n+1)`` descending; ``delay (S,)`` whole samples. Returns
    ``(S, n + len(d_c) + max(delay))`` coefficients of ``a z^d d_c - b n_c`` (descending,
    leading zeros where a scenario has less delay than the maximum).
    """
    b = np.atleast_2d(np.asarray(b, np.float64))
    a = np.atleast_2d(np.asarray(a, np.float64))
    S = a.shape[0]
    delay = np.broadcast_to(np.asarray(delay, np.int64), (S,))
    dmax = int(delay.max()) if S else 0
    ad = np.array([np.convolve(a[s], d_c) for s in range(S)]) if S < 64 else _batched_convolve(a, d_c)
    bn = _batched_convolve(b, n_c)
    deg = ad.shape[1] - 1 + dmax
    out = np.zeros((S, deg + 1))
    for s_d in np.unique(delay):
        rows = delay == s_d
        # a z^d d_c: shift left by d (multiply by z^d), aligned to the right end
        block = np.zeros((rows.sum(), deg + 1))
        w = ad.shape[1]
        block[:, deg + 1 - w - s_d: deg + 1 - s_d] = ad[rows]
        out[rows] = block
    out[:, deg + 1 - bn.shape[1]:] -= bn
    return out


def _batched_convolve(x, h):
    x = np.asarray(x, np.float64)
    h = np.asarray(h, np.float64)
    out = np.zeros((x.shape[0], x.shape[1] + h.size - 1))
    for j, hj in enumerate(h):
        out[:, j:j + x.shape[1]] += hj * x
    return out


def jury_stable(coeffs) -> np.ndarray:
    """Jury (Schur-Cohn) test: True where all roots of the polynomial are strictly inside the unit circle.

    ``coeffs (..., m+1)`` in descending powers (``numpy.poly`` order); leading zeros are
    stripped per row (they only lower the degree). The recursion: for
    ``p(z) = sum_i c_i z^i`` of degree ``m`` with ``gamma = c_0 / c_m``, the polynomial
    is Schur-stable iff ``|gamma| < 1`` and ``(p(z) - gamma p~(z)) / z`` is, where
    ``p~`` is ``p`` with its coefficients reversed. Vectorised over leading axes.
    """
    c = np.asarray(coeffs, np.float64)
    shape = c.shape[:-1]
    c = c.reshape(-1, c.shape[-1])
    out = np.zeros(c.shape[0], bool)
    nonzero = c != 0
    first = np.where(nonzero.any(axis=1), nonzero.argmax(axis=1), -1)
    for lead in np.unique(first):
        if lead < 0:
            continue  # the zero polynomial: not stable
        rows = np.flatnonzero(first == lead)
        p = c[rows, lead:][:, ::-1].copy()  # ascending powers; p[:, -1] is the leading coefficient
        ok = np.ones(rows.size, bool)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            while p.shape[1] > 1:
                gamma = p[:, 0] / p[:, -1]
                ok &= np.abs(gamma) < 1.0
                p = (p - gamma[:, None] * p[:, ::-1])[:, 1:]
        out[rows] = ok
    return out.reshape(shape)


def perturbed_loop_stable(design, Ap, Bp, Cp, gain, delay, g: float = 1.0):
    """Linear closed-loop stability of each perturbed plant with the nominal controller.

    ``Ap (S, n, n)`` etc. (or one plant broadcast), ``gain (S,)`` scales the plant,
    ``delay (S,)`` in samples. Dead-zone, friction and quantisation are nonlinear and
    are judged by simulation instead. Returns a boolean ``(S,)``.
    """
    n_c, d_c = controller_tf(design, g)
    gain = np.asarray(gain, np.float64).reshape(-1)
    S = gain.size
    Ap = np.broadcast_to(np.asarray(Ap, np.float64), (S,) + np.shape(Ap)[-2:])
    Bp = np.broadcast_to(np.asarray(Bp, np.float64), (S,) + np.shape(Bp)[-2:])
    Cp = np.broadcast_to(np.asarray(Cp, np.float64), (S,) + np.shape(Cp)[-2:])
    from .perturbations import is_companion

    if is_companion(Ap, Bp):
        a = np.concatenate([np.ones((S, 1)), -Ap[:, -1, ::-1]], axis=1)
        b = Cp[:, 0, ::-1]
    else:
        a = np.array([np.poly(Ap[s]) for s in range(S)])
        b = np.array([tf_numerator(Ap[s], Bp[s], Cp[s]) for s in range(S)])
    return jury_stable(closed_loop_charpoly(b * gain[:, None], a, n_c, d_c, delay))
