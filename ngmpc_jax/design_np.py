"""The controller's design from its primary numbers, in NumPy float64 (no JAX).

``ngmpc verify`` recomputes every derived number of a gain file with this module and
compares: a file whose matrices do not follow from its plant and parameters is refused.
It is written from the paper's equations in their direct, non-recursive form, apart from
the traced design of :mod:`ngmpc_jax.design` (Wang's recursion, ``lax.scan``):

* augmented model, eq. (8); Laguerre network, eqs. (16)-(18);
* ``Omega = G' G + R I`` and ``Psi = G' F`` with ``Y = F x + Phi dU``, ``dU = Lstack eta``,
  ``G = Phi Lstack`` (eqs. 12-14, 19-22; ``Q = C' C``);
* ``K_eta = Omega^-1 Psi``, ``K_mpc = L(0)' K_eta`` (eq. 24); rows ``M``, ``Mdu`` (eq. 26);
* the observer gain by Ackermann's formula (eq. 15);
* the QP's projection form (:func:`ngmpc_jax.dual_qp.prepare`);
* the closed-loop matrix of the nominal loop and its ``k_nl`` stability bound
  (:mod:`ngmpc_jax.stability` states the coordinates).
"""

from __future__ import annotations

import numpy as np

from . import dual_qp
from .laguerre import lagd

__all__ = ["augment", "laguerre_rows", "omega_psi", "observer_gain", "design", "closed_loop_matrix",
           "spectral_radius", "knl_stability_bound"]


def augment(Ap, Bp, Cp):
    """``(A, B, C)`` of eq. (8) with ``B (na,)`` and ``C (na,)``."""
    Ap = np.asarray(Ap, np.float64)
    Bp, Cp = np.asarray(Bp, np.float64).reshape(-1), np.asarray(Cp, np.float64).reshape(-1)
    n = Ap.shape[0]
    A = np.eye(n + 1)
    A[:n, :n] = Ap
    A[n, :n] = Cp @ Ap
    B = np.concatenate([Bp, [Cp @ Bp]])
    C = np.zeros(n + 1)
    C[n] = 1.0
    return A, B, C


def laguerre_rows(alpha: float, N: int, length: int):
    """``(Al, L0, Ls)`` with ``Ls (length, N)``: row ``i`` is ``L(i)' = (Al^i L(0))'``."""
    Al, L0 = lagd(float(alpha), int(N), xp=np)
    Ls = np.zeros((length, N))
    v = L0.copy()
    for i in range(length):
        Ls[i] = v
        v = Al @ v
    return Al, L0, Ls


def omega_psi(A, B, C, Ls, R: float, Np: int):
    """``Omega, Psi`` from the stacked prediction ``Y = F x + Phi dU`` (eqs. 12-14, 22)."""
    na = A.shape[0]
    N = Ls.shape[1]
    F = np.zeros((Np, na))
    markov = np.zeros(Np)   # C A^i B
    Ai = np.eye(na)
    for i in range(Np):
        markov[i] = C @ Ai @ B
        Ai = A @ Ai
        F[i] = C @ Ai
    Phi = np.zeros((Np, Np))
    for i in range(Np):
        Phi[i, :i + 1] = markov[i::-1]
    Gm = Phi @ Ls[:Np]
    return Gm.T @ Gm + float(R) * np.eye(N), Gm.T @ F


def observer_gain(A, C, poles):
    """Ackermann: ``K_obs = p(A) O^-1 e_n`` places ``eig(A - K_obs C)`` at ``poles``."""
    na = A.shape[0]
    pA = np.eye(na)
    for p in np.asarray(poles, np.float64):
        pA = pA @ (A - p * np.eye(na))
    O = np.vstack([C @ np.linalg.matrix_power(A, i) for i in range(na)])
    e = np.zeros(na)
    e[-1] = 1.0
    return pA @ np.linalg.solve(O, e)


def design(Ap, Bp, Cp, *, alpha, N, Np, R, n_constrained, has_rate_limits, poles) -> dict:
    """Every derived number of a gain file, keyed as in ``docs/gain-file.md``."""
    A, B, C = augment(Ap, Bp, Cp)
    m = int(n_constrained)
    Al, L0, Ls = laguerre_rows(alpha, N, max(int(Np), m))
    Omega, Psi = omega_psi(A, B, C, Ls, R, int(Np))
    K_eta = np.linalg.solve(Omega, Psi)
    M = np.cumsum(Ls[:m], axis=0)
    Mdu = Ls[:m].copy()
    G = dual_qp.stack_rows(M, Mdu, has_rate_limits)
    return {"A": A, "B": B, "C": C, "Al": Al, "L0": L0, "Omega": Omega, "Psi": Psi, "K_eta": K_eta,
            "K_mpc": L0 @ K_eta, "M": M, "Mdu": Mdu, "K_obs": observer_gain(A, C, poles), "G": G,
            **dual_qp.prepare(Omega, Psi, G, L0)}


def closed_loop_matrix(Ap, Bp, Cp, A, B, C, K_mpc, K_obs, g=1.0, xp=np):
    """``Acl(g)`` over ``z = [xp; xhat; u(k-1)]`` (:mod:`ngmpc_jax.stability` states the loop),
    ``(2n+2, 2n+2)``. The one definition: :func:`ngmpc_jax.stability.closed_loop_matrix` calls it
    with ``xp = jax.numpy`` (traced, differentiable), ``ngmpc verify`` with NumPy."""
    Ap = xp.asarray(Ap)
    n = Ap.shape[0]
    na = n + 1
    dt = Ap.dtype
    Bp, Cp = xp.reshape(xp.asarray(Bp), (n, 1)), xp.reshape(xp.asarray(Cp), (1, n))
    B, C, Ko = (xp.reshape(xp.asarray(x), s) for x, s in ((B, (na, 1)), (C, (1, na)), (K_obs, (na, 1))))
    Kg = xp.asarray(K_mpc) * xp.concatenate([xp.ones((n,), dt), xp.reshape(xp.asarray(g, dt), (1,))])
    du_row = xp.concatenate([xp.zeros((n,), dt), -Kg, xp.zeros((1,), dt)])
    u_row = du_row + xp.concatenate([xp.zeros((n + na,), dt), xp.ones((1,), dt)])
    xp_rows = xp.concatenate([Ap, xp.zeros((n, na + 1), dt)], axis=1) + Bp @ u_row[None, :]
    xh_rows = xp.concatenate([Ko @ Cp, xp.asarray(A) - Ko @ C, xp.zeros((na, 1), dt)], axis=1) + B @ du_row[None, :]
    return xp.concatenate([xp_rows, xh_rows, u_row[None, :]], axis=0)


def delayed_loop_matrix(Ap, Bp, Cp, A, B, C, K_mpc, K_obs, gain, delay: int, D: int, xp=np):
    """The linearised loop of a perturbed plant: gain ``gain`` on the drive and ``delay`` whole
    samples of transport delay (``0 <= delay <= D``), with the nominal controller at ``k_nl = 1``.

    State ``[xp (n); xhat (n+1); w (max(D, 1))]`` with ``w_j = u(k-1-j)``: ``du = -K_mpc xhat``,
    ``u(k) = w_0 + du``, the plant is driven by ``gain u(k - delay)``, the observer sees the
    plant's true output. Its eigenvalues are the roots of the Jury test's characteristic
    polynomial (:func:`ngmpc_jax.stability.perturbed_loop_stable`), plus zeros for unused
    delay states. ``delay`` may be traced (one-hot selection; ``xp = jax.numpy``).
    """
    Ap = xp.asarray(Ap)
    n = Ap.shape[0]
    na = n + 1
    W = max(int(D), 1)
    dt = Ap.dtype
    Bp, Cp = xp.reshape(xp.asarray(Bp), (n, 1)), xp.reshape(xp.asarray(Cp), (1, n))
    B, C, Ko = (xp.reshape(xp.asarray(x), s) for x, s in ((B, (na, 1)), (C, (1, na)), (K_obs, (na, 1))))
    K = xp.reshape(xp.asarray(K_mpc), (1, na))
    e0 = xp.concatenate([xp.ones((1,), dt), xp.zeros((W - 1,), dt)])[None, :]          # w_0
    # u(k) as a row over [xp, xhat, w]
    u_row = xp.concatenate([xp.zeros((1, n), dt), -K, e0], axis=1)
    du_row = xp.concatenate([xp.zeros((1, n), dt), -K, xp.zeros((1, W), dt)], axis=1)
    # u(k - d): u(k) for d = 0, else w_{d-1}
    delay = xp.asarray(delay)
    sel = (xp.arange(1, W + 1, dtype=delay.dtype) == delay).astype(dt)[None, :]
    v_row = xp.where(delay == 0, u_row, xp.concatenate([xp.zeros((1, n + na), dt), sel], axis=1))
    xp_rows = xp.concatenate([Ap, xp.zeros((n, na + W), dt)], axis=1) + gain * (Bp @ v_row)
    xh_rows = xp.concatenate([Ko @ Cp, xp.asarray(A) - Ko @ C, xp.zeros((na, W), dt)], axis=1) + B @ du_row
    shift = xp.concatenate([xp.zeros((W - 1, n + na), dt), xp.eye(W - 1, W, dtype=dt)], axis=1)
    w_rows = xp.concatenate([u_row, shift], axis=0)
    return xp.concatenate([xp_rows, xh_rows, w_rows], axis=0)


def spectral_radius(M) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(M))))


def knl_stability_bound(Ap, Bp, Cp, A, B, C, K_mpc, K_obs, *, tol: float = 1e-4, g_max: float = 1e4) -> float:
    """Smallest constant ``g >= 1`` with spectral radius >= 1 (doubling, then bisection to ``tol``)."""
    def rho(g):
        return spectral_radius(closed_loop_matrix(Ap, Bp, Cp, A, B, C, K_mpc, K_obs, g))

    if rho(1.0) >= 1.0:
        return 1.0
    lo, hi = 1.0, 2.0
    while rho(hi) < 1.0:
        lo, hi = hi, 2.0 * hi
        if hi > g_max:
            return float("inf")
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if rho(mid) < 1.0:
            lo = mid
        else:
            hi = mid
    return hi
