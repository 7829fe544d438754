"""Laguerre-based DMPC design of Liuping Wang, eqs. (19)-(26).

With ``phi(m)^T = sum_{i=0}^{m-1} A^(m-1-i) B L(i)^T`` (shape ``(n+1, N)``), the
cost of eq. (19), ``J = sum_{m=1}^{Np} x(k+m|k)^T Q x(k+m|k) + eta^T R eta``
with ``Q = C^T C`` (eq. 20) and ``R = r I_N``, is minimised by eq. (22)::

    Omega = sum_m phi(m) Q phi(m)^T + R          (N, N)
    Psi   = sum_m phi(m) Q A^m                   (N, n+1)
    eta   = -Omega^-1 Psi x(k)
    du(k) = L(0)^T eta = -K_mpc x(k),  K_mpc = L(0)^T Omega^-1 Psi   (eq. 24)

This is Wang's ``dmpc`` recursion ``S(m) = A S(m-1) + B L(m-1)^T`` with
``S(1) = B L(0)^T``. Everything is ``jax.numpy``: gradients flow to ``R`` and
``alpha``. Constraint rows (eq. 26, Wang's ``Mu``): row ``j`` (``j = 0..m-1``)
is ``sum_{i<=j} L(i)^T`` so that ``u(k+j) = u(k-1) + M[j] eta``; the rate rows
(Wang's ``Mdu``) are ``L(j)^T`` so that ``du(k+j) = L(j)^T eta``.
"""

from __future__ import annotations

from . import _x64  # noqa: F401  (float64 on)

import jax
import jax.numpy as jnp

from .laguerre import lagd, laguerre_sequence

__all__ = ["omega_psi", "kmpc", "amplitude_rows", "rate_rows"]


def omega_psi(A, B, alpha, R, N: int, Np: int):
    """``(Omega, Psi, Al, L0)`` for the augmented model ``(A, B)`` with ``Q = C^T C``.

    ``Q = C^T C`` with ``C = [0 .. 0 1]`` selects the last state, so
    ``phi Q phi^T = s s^T`` and ``phi Q A^m = s A^m[-1]`` with ``s = S[-1]``.
    """
    Al, L0 = lagd(alpha, N)
    S_in = B @ L0[None, :]  # (n+1, N)

    def body(carry, _):
        S, AlT_pow, A_pow = carry
        s = S[-1]  # C S, shape (N,)
        om = jnp.outer(s, s)
        ps = jnp.outer(s, A_pow[-1])
        AlT_pow = AlT_pow @ Al.T
        A_pow = A @ A_pow
        S = A @ S + S_in @ AlT_pow
        return (S, AlT_pow, A_pow), (om, ps)

    init = (S_in, jnp.eye(N, dtype=A.dtype), A)
    _, (oms, pss) = jax.lax.scan(body, init, None, length=Np)
    Omega = oms.sum(0) + R * jnp.eye(N, dtype=A.dtype)
    Psi = pss.sum(0)
    return Omega, Psi, Al, L0


def kmpc(Omega, Psi, L0):
    """State-feedback gain ``K_mpc = L(0)^T Omega^-1 Psi`` of eq. (24), shape ``(n+1,)``."""
    return L0 @ jnp.linalg.solve(Omega, Psi)


def amplitude_rows(Al, L0, m: int):
    """Rows of ``M`` in eq. (26) for ``m`` constrained samples: ``(m, N)``."""
    Ls = laguerre_sequence(Al, L0, m)
    return jnp.cumsum(Ls, axis=0)


def rate_rows(Al, L0, m: int):
    """Rows ``L(j)^T`` bounding ``du(k+j)`` for ``j < m``: ``(m, N)``."""
    return laguerre_sequence(Al, L0, m)
