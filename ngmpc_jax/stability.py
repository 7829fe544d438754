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

import jax.numpy as jnp
import numpy as np

__all__ = ["closed_loop_matrix", "spectral_radius", "knl_stability_bound"]


def closed_loop_matrix(plant, design, g=1.0):
    """``Acl(g)`` of shape ``(2n+2, 2n+2)`` (jax.numpy; differentiable)."""
    Ap, Bp, Cp = plant.Ap, plant.Bp, plant.Cp
    n = Ap.shape[0]
    na = n + 1
    dt = Ap.dtype
    Kg = design.K_mpc * jnp.concatenate([jnp.ones((n,), dt), jnp.reshape(jnp.asarray(g, dt), (1,))])
    # Row vectors over z = [xp, xhat, u_prev].
    du_row = jnp.concatenate([jnp.zeros((n,), dt), -Kg, jnp.zeros((1,), dt)])
    u_row = du_row + jnp.concatenate([jnp.zeros((n + na,), dt), jnp.ones((1,), dt)])
    xp_rows = jnp.concatenate([Ap, jnp.zeros((n, na + 1), dt)], axis=1) + Bp @ u_row[None, :]
    Ko = design.K_obs[:, None]
    xh_rows = (jnp.concatenate([Ko @ Cp, design.A - Ko @ design.C, jnp.zeros((na, 1), dt)], axis=1)
               + design.B @ du_row[None, :])
    return jnp.concatenate([xp_rows, xh_rows, u_row[None, :]], axis=0)


def spectral_radius(M):
    """``max |eig(M)|``."""
    return jnp.max(jnp.abs(jnp.linalg.eigvals(M)))


def knl_stability_bound(plant, design, *, tol: float = 1e-3, g_max: float = 1e4) -> float:
    """Smallest constant ``g >= 1`` at which ``Acl(g)`` has spectral radius >= 1.

    Found by bracketing upward from 1 (doubling) and bisection to ``tol``, in
    float64 with NumPy eigenvalues. Returns 1.0 if the loop is already unstable
    at ``g = 1`` and ``inf`` if it stays stable up to ``g_max``.
    """
    def rho(g):
        M = np.asarray(closed_loop_matrix(plant, design, g), dtype=np.float64)
        return float(np.max(np.abs(np.linalg.eigvals(M))))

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
