"""Observer of eq. (15) in the predictor form of Wang's ``simuob``.

``xhat(k+1) = A xhat(k) + B du(k) + K_obs (y(k) - C xhat(k))`` on the
augmented model (shapes of :mod:`ngmpc_jax.model`; ``xhat (n+1,)``, y in mm,
du in PWM counts per sample). The gain places the eigenvalues of
``A - K_obs C`` at the given poles. For one output the gain is unique and
Ackermann's formula gives it in closed form, differentiable in the poles::

    K_obs = p(A) O^-1 e_n,   p(z) = prod_i (z - pole_i),   O = [C; CA; ...; CA^(n-1)]

(checked against ``scipy.signal.place_poles`` in the tests).
"""

from __future__ import annotations

from . import _x64  # noqa: F401  (float64 on)

import jax.numpy as jnp

from ._soa import matvec
from .model import observability_matrix

__all__ = ["observer_gain", "observer_update"]


def observer_gain(A, C, poles):
    """Observer gain ``K_obs`` of shape ``(n+1,)`` placing ``eig(A - K_obs C)`` at ``poles``."""
    n = A.shape[0]
    eye = jnp.eye(n, dtype=A.dtype)
    pA = eye
    for i in range(n):
        pA = pA @ (A - poles[i] * eye)
    O = observability_matrix(A, C, xp=jnp)
    e_n = jnp.zeros((n,), dtype=A.dtype).at[-1].set(1.0)
    return pA @ jnp.linalg.solve(O, e_n)


def observer_update(A, B, K_obs, xhat: tuple, du, y) -> tuple:
    """One step of eq. (15): ``A xhat + B du + K_obs (y - C xhat)`` with ``C xhat = xhat[-1]``.

    ``xhat`` is a tuple of ``n+1`` scalars (see :mod:`ngmpc_jax._soa`).
    """
    innovation = y - xhat[-1]
    Ax = matvec(A, xhat)
    return tuple(Ax[i] + B[i, 0] * du + K_obs[i] * innovation for i in range(len(xhat)))
