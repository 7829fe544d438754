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

Anti-hunting options (``[anti_hunting]``, issue 17; off by default, and then none of this runs
and the loop is the paper's, bit for bit). With ``e = yhat(k) - r`` as in 1, ``d = deadband_mm``,
``c = u_comp_pwm`` and "in the band" meaning ``|e| < d``:

* ``deadband = "hold"``: in the band ``du(k) = 0`` (the command is held: the integral action
  stops winding up against static friction); outside it, ``du`` of 3;
* ``deadband = "freeze"``: in the band the error state fed to the law is 0, ``xs = [dxhat; 0]``
  (the integrator frozen, the damping of ``dxhat`` kept); outside it, ``xs`` of 2;
* ``friction_comp``: after 4 the command sent is ``u_out(k) = clip(u(k) + c s(e), u_min, u_max)``
  with ``s(e) = sign(r - yhat) = +1, 0, -1`` outside the band and ``0`` in it (no band: everywhere),
  and ``0`` on a sensor fault. ``u(k)``, the law's own command, stays the state (``u(k-1)`` of the
  next sample) and ``du`` of the observer: the offset is the inverse of the valves' dead zone and
  of Coulomb friction, which the linear model does not hold. ``u_out - u(k)`` is kept
  (``c_last``) for :func:`controller_applied`.

The gradient and hybrid tuners (``Static.smooth_anti_hunting``) run smooth forms instead, so gradients
reach ``d`` and ``c``: the band's step becomes ``w(e) = sigmoid((|e| - d) / deadband_smooth_mm)`` (``du w`` for
hold, ``xs[-1] w`` for freeze) and ``s(e) = tanh((r - yhat) / comp_smooth_mm) w(e)``. The
exported controllers (real-time, C, MATLAB) implement the exact rules only.
"""

from __future__ import annotations

from . import _x64  # noqa: F401  (float64 on)

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import qp
from ._soa import computed_once, matvec
from .design import Design, Params, Static
from .nonlinear_gain import scaled_error

__all__ = ["ControllerState", "ControllerOutput", "controller_init", "controller_applied", "controller_step", "scaled_state",
           "Y_INVALID", "R_INVALID", "R_CLAMPED", "QP_CUT"]

# Status bits of one sample (the same numbers in the real-time controller and the C).
Y_INVALID = 1   # measurement not finite or outside [y_min, y_max]: valves shut, observer on its model
R_INVALID = 2   # reference not finite: the last valid reference was used
R_CLAMPED = 4   # reference outside [r_min, r_max]: clamped
QP_CUT = 8      # the QP search stopped at its iteration limit (the command is still within limits)


class ControllerState(NamedTuple):
    """Observer estimate ``xhat`` of ``[dxp; y]`` (a tuple of ``n+1`` scalars, see
    :mod:`ngmpc_jax._soa`), ``u_prev`` = u(k-1) in PWM counts (the law's command), ``r_last``, the
    last valid reference in mm, and ``c_last``, the friction compensation of the last command
    sent (``u_out - u``; ``None``, no leaf, unless ``Static.friction_comp``)."""

    xhat: tuple
    u_prev: object
    r_last: object
    c_last: object = None


class ControllerOutput(NamedTuple):
    u: object        # u(k), PWM counts
    du: object       # du(k) = u(k) - u(k-1), as applied
    status: object   # int32 bits (Y_INVALID, R_INVALID, R_CLAMPED, QP_CUT)


def controller_init(n_aug: int, dtype=jnp.float64, y0=0.0, u0=0.0, static=None) -> ControllerState:
    """The controller at rest at ``y0`` mm with ``u0`` PWM counts applied (a bumpless start).

    ``xhat = (0, ..., 0, y0')`` (no motion, the rod at ``y0'``), ``u(-1) = u0'`` and a last valid
    reference of ``y0'`` clipped to ``[r_min, r_max]``, where ``y0'`` is ``y0`` if finite, else 0,
    clipped to ``[y_min, y_max]``, and ``u0'`` is ``u0`` if finite, else 0, clipped to
    ``[u_min, u_max]`` (the limits of ``static``; none without it). Started so, with ``r = y0``
    the first command is ``u0'`` exactly. The defaults give the zero state. The generated C's
    ``ngmpc_init(s, y0_mm, u0_pwm)`` and the real-time controller's ``reset`` are the same rule.
    """
    y0 = jnp.asarray(y0, dtype)
    u0 = jnp.asarray(u0, dtype)
    y0 = jnp.where(jnp.isfinite(y0), y0, jnp.zeros((), dtype))
    u0 = jnp.where(jnp.isfinite(u0), u0, jnp.zeros((), dtype))
    r0 = y0
    if static is not None:
        y0 = jnp.clip(y0, static.y_min, static.y_max)
        u0 = jnp.clip(u0, static.u_min, static.u_max)
        r0 = jnp.clip(y0, static.r_min, static.r_max)
    z = jnp.zeros((), dtype)
    c0 = z if static is not None and static.friction_comp else None
    return ControllerState(tuple(z for _ in range(n_aug - 1)) + (y0,), u0, r0, c0)


def controller_applied(design: Design, static: Static, state: ControllerState, u_applied) -> ControllerState:
    """The state after the last step, told the command the drive actually applied (clipped,
    rounded or interlocked): ``xhat += B (u_a - u(k))`` and ``u(k) = u_a``, with ``u_a`` clipped
    to ``[u_min, u_max]``; a non-finite ``u_a`` changes nothing, and a correction that would make
    ``xhat`` non-finite leaves ``xhat`` as it is. The observer update is linear in ``du``, so this is
    exactly the state that a step which had produced ``u_a`` would have left. With friction
    compensation ``u_a`` is the command sent, and the law's is ``u_a - c_last`` (then clipped)."""
    ua = jnp.asarray(u_applied, state.u_prev.dtype)
    ok = jnp.isfinite(ua)
    if static.friction_comp:
        ua = ua - state.c_last
    ua = jnp.clip(jnp.where(ok, ua, state.u_prev), static.u_min, static.u_max)
    ua = jnp.where(ok, ua, state.u_prev)
    d = ua - state.u_prev
    xhat = tuple(x + design.B[i, 0] * d for i, x in enumerate(state.xhat))
    finite = jnp.all(jnp.stack([jnp.isfinite(x) for x in xhat]))
    xhat = tuple(jnp.where(finite, a, b) for a, b in zip(xhat, state.xhat))
    return state._replace(xhat=xhat, u_prev=ua)


def scaled_state(xhat: tuple, r, k, e_max) -> tuple:
    """``(dxhat..., k_nl(e) e)`` with ``e = yhat - r`` (eq. 30)."""
    return tuple(xhat[:-1]) + (scaled_error(xhat[-1] - r, k, e_max),)


def band_weight(e, params: Params, static: Static):
    """Outside the dead band: 1 outside, 0 inside (``|e| < deadband_mm``); the tuner's smooth form
    ``sigmoid((|e| - deadband_mm) / deadband_smooth_mm)``. 1 (a Python float) with no band."""
    if static.deadband == "off":
        return 1.0
    if static.smooth_anti_hunting:
        return jax.nn.sigmoid((jnp.abs(e) - params.deadband_mm) / static.deadband_smooth_mm)
    return jnp.where(jnp.abs(e) < params.deadband_mm, 0.0, 1.0).astype(e.dtype)


def compensation(e, w, params: Params, static: Static):
    """The friction compensation ``c s(e)`` (module docstring) before the fault test and the clip."""
    if static.smooth_anti_hunting:
        return params.u_comp_pwm * jnp.tanh(-e / static.comp_smooth_mm) * w
    one = jnp.ones((), e.dtype)
    s = jnp.where(e < 0, one, jnp.where(e > 0, -one, jnp.zeros((), e.dtype)))
    return jnp.where(w > 0, params.u_comp_pwm * s, jnp.zeros((), e.dtype))


def controller_step(design: Design, params: Params, static: Static, state: ControllerState, y, r):
    """One sample of the loop above. Returns ``(next_state, ControllerOutput)``."""
    r_ok = jnp.isfinite(r)
    r_in = jnp.where(r_ok, r, state.r_last)
    r_c = jnp.clip(r_in, static.r_min, static.r_max)
    y_ok = jnp.isfinite(y) & (y >= static.y_min) & (y <= static.y_max)
    xs = scaled_state(state.xhat, r_c, params.k, params.e_max)
    if static.anti_hunting:
        e = state.xhat[-1] - r_c
        w = band_weight(e, params, static)
        if static.deadband == "freeze":
            xs = xs[:-1] + ((xs[-1] * w if static.smooth_anti_hunting
                             else jnp.where(w > 0, xs[-1], jnp.zeros((), xs[-1].dtype))),)
    du_law, cut = qp.constrained_du(design, static, xs, state.u_prev)
    if static.deadband == "hold":
        du_law = du_law * w if static.smooth_anti_hunting else jnp.where(w > 0, du_law, jnp.zeros((), du_law.dtype))
    lo, hi = qp.du_bounds(static, state.u_prev)
    du = jnp.where(y_ok, du_law, jnp.clip(-state.u_prev, lo, hi))  # a fault shuts the valves
    # computed_once: the same numbers, computed once per sample instead of once in every kernel
    # that reads them (XLA's CPU fusion recomputed the law and the checks for each observer
    # state: 795 -> 278 operations per scenario-step, a rollout 2.5-3x faster; _soa.py).
    (du,) = computed_once(du)
    u_raw = state.u_prev + du
    u = jnp.clip(u_raw, static.u_min, static.u_max)
    du = jnp.where(u == u_raw, du, u - state.u_prev)
    innovation = jnp.where(y_ok, y - state.xhat[-1], jnp.zeros((), u.dtype))
    u, du, innovation = computed_once(u, du, innovation)
    Ax = matvec(design.A, state.xhat)
    xhat = tuple(Ax[i] + design.B[i, 0] * du + design.K_obs[i] * innovation for i in range(len(state.xhat)))
    xhat = computed_once(*xhat)
    finite = jnp.all(jnp.stack([jnp.isfinite(x) for x in xhat]))
    (finite,) = computed_once(jnp.where(finite, 1.0, 0.0).astype(u.dtype))  # once, not per state
    xhat = tuple(jnp.where(finite > 0, a, b) for a, b in zip(xhat, state.xhat))
    status = (jnp.where(y_ok, 0, Y_INVALID) + jnp.where(r_ok, 0, R_INVALID)
              + jnp.where(r_c == r_in, 0, R_CLAMPED) + jnp.where(cut & y_ok, QP_CUT, 0)).astype(jnp.int32)
    if not static.friction_comp:
        return ControllerState(xhat, u, r_c), ControllerOutput(u, du, status)
    c = jnp.where(y_ok, compensation(e, w, params, static), jnp.zeros((), u.dtype))
    u_out = jnp.clip(u + c, static.u_min, static.u_max)
    return ControllerState(xhat, u, r_c, u_out - u), ControllerOutput(u_out, du, status)
