"""The NG-CMPC law of eq. (30) with the observer of eq. (15), as an ``init``/``step`` pair.

Loop semantics (followed exactly by the rollout, the real-time controller and
the generated C). At sample ``k``, given the measurement ``y(k)`` (mm) and the
reference ``r`` (mm):

1. ``e(k) = yhat(k) - r`` with ``yhat(k) = xhat(k)[-1]`` (the paper: "all the
   actual state variable x(k) will be replaced with the observed state");
2. the state fed to the law is ``xs = [dxhat(k); k_nl(e) e(k)]`` (eqs. 27, 30);
3. ``eta`` solves the constrained problem: minimise
   ``1/2 eta^T Omega eta + eta^T Psi xs`` subject to
   ``u_min <= u(k-1) + M eta <= u_max`` over ``n_constrained`` samples (eq. 26)
   and, if set, ``du_min <= Mdu eta <= du_max``. With ``n_constrained = 1``
   and no rate limits the solution is exact in closed form,
   ``u(k) = clip(u(k-1) + du_unc, u_min, u_max)``;
4. ``du(k) = L(0)^T eta``, ``u(k) = u(k-1) + du(k)`` (eqs. 23, 25), applied
   over ``[k Ts, (k+1) Ts)``;
5. ``xhat(k+1) = A xhat(k) + B du(k) + K_obs (y(k) - C xhat(k))`` (eq. 15).

CMPC is the same loop with ``k = 0`` (then ``k_nl = 1``).
"""

from __future__ import annotations

from . import _x64  # noqa: F401  (float64 on)

from typing import NamedTuple

import jax.numpy as jnp

from . import qp
from .design import Design, Params, Static
from .nonlinear_gain import k_nl
from .observer import observer_update

__all__ = ["ControllerState", "controller_init", "controller_step", "scaled_state"]


class ControllerState(NamedTuple):
    """Observer estimate ``xhat`` of ``[dxp; y]`` (a tuple of ``n+1`` scalars, see
    :mod:`ngmpc_jax._soa`) and ``u_prev`` = u(k-1) in PWM counts."""

    xhat: tuple
    u_prev: object


def controller_init(n_aug: int, dtype=jnp.float64) -> ControllerState:
    """Zero observer state and ``u(-1) = 0``."""
    z = jnp.zeros((), dtype)
    return ControllerState(tuple(z for _ in range(n_aug)), z)


def scaled_state(xhat: tuple, r, k, e_max) -> tuple:
    """``(dxhat..., k_nl(e) e)`` with ``e = yhat - r`` (eq. 30)."""
    e = xhat[-1] - r
    return tuple(xhat[:-1]) + (k_nl(e, k, e_max) * e,)


def controller_step(design: Design, params: Params, static: Static,
                    state: ControllerState, y, r):
    """One sample of the loop above. Returns ``(next_state, (u, du))``."""
    xs = scaled_state(state.xhat, r, params.k, params.e_max)
    du = qp.constrained_du(design, static, xs, state.u_prev)
    u = state.u_prev + du
    xhat = observer_update(design.A, design.B, design.K_obs, state.xhat, du, y)
    return ControllerState(xhat, u), (u, du)
