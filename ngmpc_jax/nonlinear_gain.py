"""The nonlinear gain of eqs. (27)-(29).

``f(e) = k_nl(e) e`` with ``k_nl(e) = cosh(k sat(e, e_max))`` and
``sat(e, e_max) = clip(e, -e_max, e_max)``; ``e`` is in mm. ``k = 0`` gives
``k_nl = 1`` (CMPC). Sector bound (eq. 29): ``1 <= k_nl(e) <= cosh(k e_max)``.
Paper: ``k = 12``, ``e_max = 0.1`` give ``k_nl(e_max) = 1.811``.
"""

from __future__ import annotations

from . import _x64  # noqa: F401  (float64 on)

import jax.numpy as jnp

__all__ = ["k_nl", "k_nl_max", "scaled_error"]


def k_nl(e, k, e_max):
    """``cosh(k sat(e, e_max))``, eq. (28)."""
    return jnp.cosh(k * jnp.clip(e, -e_max, e_max))


def k_nl_max(k, e_max):
    """The upper end of the sector, ``k_nl(e_max) = cosh(k e_max)``, eq. (29)."""
    return jnp.cosh(k * e_max)


def scaled_error(e, k, e_max):
    """``f(e) = k_nl(e) e``, eq. (27)."""
    return k_nl(e, k, e_max) * e
