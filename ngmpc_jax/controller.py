"""The NG-CMPC law of eq. (30) with the observer of eq. (15), as an ``init``/``step`` pair.

Loop semantics (followed exactly by the rollout, the real-time controller and the
generated C; ``docs/gain-file.md`` states them for implementers). At sample ``k``, given
the measurement ``y(k)`` (mm) and the reference ``r`` (mm):

0. Input checks (the controller never emits a non-finite command or one outside its
   limits, whatever it is fed):

   * ``r`` not finite: the last valid reference is used (status ``R_INVALID``); a finite
     ``r`` outside ``[r_min, r_max]`` is clamped to it (``R_CLAMPED``);
   * ``y`` not finite or outside ``[y_min, y_max]`` (a sensor fault): the valves are shut,
     ``u -> 0`` as fast as the rate limits allow, and the observer runs on its model
     alone (no innovation) (``Y_INVALID``). Good samples resume normal control at once;
     the observer state is never written with a non-finite number.

1. ``e(k) = yhat(k) - r`` with ``yhat(k) = xhat(k)[-1]`` (the paper: "all the
   actual state variable x(k) will be replaced with the observed state");
2. the state fed to the law is ``xs = [dxhat(k); k_nl(e) e(k)]`` (eqs. 27, 30);
3. ``eta`` solves the constrained problem: minimise
   ``1/2 eta^T Omega eta + eta^T Psi xs`` subject to
   ``u_min <= u(k-1) + M eta <= u_max`` over ``n_constrained`` samples (eq. 26)
   and, if set, ``du_min <= Mdu eta <= du_max`` (:mod:`ngmpc_jax.qp`); ``du = L(0)^T eta``;
4. ``u(k) = clip(u(k-1) + du(k), u_min, u_max)`` (the clip only removes round-off: ``du``
   already respects the first sample's interval) and ``du(k) = u(k) - u(k-1)`` where it
   acted, applied over ``[k Ts, (k+1) Ts)`` (eqs. 23, 25);
5. ``xhat(k+1) = A xhat(k) + B du(k) + K_obs (y(k) - C xhat(k))`` (eq. 15).

CMPC is the same loop with ``k = 0`` (then ``k_nl = 1``).
"""

from __future__ import annotations

from . import _x64  # noqa: F401  (float64 on)

from typing import NamedTuple

import jax.numpy as jnp

from . import qp
from ._soa import matvec
from .design import Design, Params, Static
from .nonlinear_gain import scaled_error

__all__ = ["ControllerState", "ControllerOutput", "controller_init", "controller_step", "scaled_state",
           "Y_INVALID", "R_INVALID", "R_CLAMPED", "QP_CUT"]

# Status bits of one sample (the same numbers in the real-time controller and the C).
Y_INVALID = 1   # measurement not finite or outside [y_min, y_max]: valves shut, observer on its model
R_INVALID = 2   # reference not finite: the last valid reference was used
R_CLAMPED = 4   # reference outside [r_min, r_max]: clamped
QP_CUT = 8      # the QP search stopped at its iteration limit (the command is still within limits)


class ControllerState(NamedTuple):
    """Observer estimate ``xhat`` of ``[dxp; y]`` (a tuple of ``n+1`` scalars, see
    :mod:`ngmpc_jax._soa`), ``u_prev`` = u(k-1) in PWM counts and ``r_last``, the last
    valid reference in mm."""

    xhat: tuple
    u_prev: object
    r_last: object


class ControllerOutput(NamedTuple):
    u: object        # u(k), PWM counts
    du: object       # du(k) = u(k) - u(k-1), as applied
    status: object   # int32 bits (Y_INVALID, R_INVALID, R_CLAMPED, QP_CUT)


def controller_init(n_aug: int, dtype=jnp.float64) -> ControllerState:
    """Zero observer state, ``u(-1) = 0`` and a last valid reference of 0 mm."""
    z = jnp.zeros((), dtype)
    return ControllerState(tuple(z for _ in range(n_aug)), z, z)


def scaled_state(xhat: tuple, r, k, e_max) -> tuple:
    """``(dxhat..., k_nl(e) e)`` with ``e = yhat - r`` (eq. 30)."""
    return tuple(xhat[:-1]) + (scaled_error(xhat[-1] - r, k, e_max),)


def controller_step(design: Design, params: Params, static: Static, state: ControllerState, y, r):
    """One sample of the loop above. Returns ``(next_state, ControllerOutput)``."""
    r_ok = jnp.isfinite(r)
    r_in = jnp.where(r_ok, r, state.r_last)
    r_c = jnp.clip(r_in, static.r_min, static.r_max)
    y_ok = jnp.isfinite(y) & (y >= static.y_min) & (y <= static.y_max)
    xs = scaled_state(state.xhat, r_c, params.k, params.e_max)
    du_law, cut = qp.constrained_du(design, static, xs, state.u_prev)
    lo, hi = qp.du_bounds(static, state.u_prev)
    du = jnp.where(y_ok, du_law, jnp.clip(-state.u_prev, lo, hi))  # a fault shuts the valves
    u_raw = state.u_prev + du
    u = jnp.clip(u_raw, static.u_min, static.u_max)
    du = jnp.where(u == u_raw, du, u - state.u_prev)
    innovation = jnp.where(y_ok, y - state.xhat[-1], jnp.zeros((), u.dtype))
    Ax = matvec(design.A, state.xhat)
    xhat = tuple(Ax[i] + design.B[i, 0] * du + design.K_obs[i] * innovation for i in range(len(state.xhat)))
    finite = jnp.all(jnp.stack([jnp.isfinite(x) for x in xhat]))
    xhat = tuple(jnp.where(finite, a, b) for a, b in zip(xhat, state.xhat))
    status = (jnp.where(y_ok, 0, Y_INVALID) + jnp.where(r_ok, 0, R_INVALID)
              + jnp.where(r_c == r_in, 0, R_CLAMPED) + jnp.where(cut & y_ok, QP_CUT, 0)).astype(jnp.int32)
    return ControllerState(xhat, u, r_c), ControllerOutput(u, du, status)
