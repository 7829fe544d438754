"""The nonlinear gain of eqs. (27)-(29), written once for every implementation.

``f(e) = k_nl(e) e`` with ``k_nl(e) = cosh(k sat(e, e_max))`` and
``sat(e, e_max) = clip(e, -e_max, e_max)``; ``e`` is in mm. ``k = 0`` gives
``k_nl = 1`` (CMPC). Sector bound (eq. 29): ``1 <= k_nl(e) <= cosh(k e_max)``.
Paper: ``k = 12``, ``e_max = 0.1`` give ``k_nl(e_max) = 1.811``.

``xp`` is the array namespace: ``jax.numpy`` (the default; the traced loop) or ``numpy`` /
:mod:`math`-like scalars for the real-time controller and the plots, which must not import
JAX. The generated C writes the same expression (``ngmpc_jax/c/ngmpc_controller.c``).
"""

from __future__ import annotations

__all__ = ["k_nl", "k_nl_max", "scaled_error"]


def _xp(xp):
    if xp is not None:
        return xp
    from . import _x64  # noqa: F401  (float64 on)
    import jax.numpy as jnp

    return jnp


def k_nl(e, k, e_max, xp=None):
    """``cosh(k sat(e, e_max))``, eq. (28)."""
    xp = _xp(xp)
    return xp.cosh(k * xp.clip(e, -e_max, e_max))


def k_nl_max(k, e_max, xp=None):
    """The upper end of the sector, ``k_nl(e_max) = cosh(k e_max)``, eq. (29)."""
    return _xp(xp).cosh(k * e_max)


def scaled_error(e, k, e_max, xp=None):
    """``f(e) = k_nl(e) e``, eq. (27): the error state the law is fed (eq. 30)."""
    return k_nl(e, k, e_max, xp) * e
