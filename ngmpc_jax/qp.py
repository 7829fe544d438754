"""The input-constrained problem of eq. (26), solved inside the traced loop.

Problem at each sample (``eta`` has ``N`` entries, ``m = n_constrained``)::

    minimise    1/2 eta^T Omega eta + eta^T Psi xs
    subject to  u_min - u(k-1) <= M eta   <= u_max - u(k-1)     (m rows, eq. 26)
                du_min         <= Mdu eta <= du_max              (m rows, optional)

With ``m = 1`` every constraint acts on the single functional ``L(0)^T eta``;
the solution is the unconstrained ``du`` clipped to the intersection of the
two intervals, which is exact.
"""

from __future__ import annotations

import jax.numpy as jnp

from ._soa import dot

__all__ = ["constrained_du", "du_bounds"]


def du_bounds(static, u_prev):
    """Interval for ``du(k)`` implied by the first constrained sample."""
    lo = static.u_min - u_prev
    hi = static.u_max - u_prev
    if static.du_min is not None:
        lo = jnp.maximum(lo, static.du_min)
    if static.du_max is not None:
        hi = jnp.minimum(hi, static.du_max)
    return lo, hi


def constrained_du(design, static, xs, u_prev):
    """``du(k) = L(0)^T eta`` for the constrained optimum ``eta`` at state ``xs``."""
    lo, hi = du_bounds(static, u_prev)
    if static.n_constrained == 1:
        du_unc = -dot(design.K_mpc, xs)
        return jnp.clip(du_unc, lo, hi)
    raise NotImplementedError("n_constrained > 1 needs the QP solver")
