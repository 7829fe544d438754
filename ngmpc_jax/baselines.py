"""The paper's baselines, PI and PFC-O, as ``init``/``step`` laws and a batched rollout.

Both run against the same plant as NG-CMPC (:mod:`ngmpc_jax.model`, simulated in
float64, optionally perturbed as in :mod:`ngmpc_jax.perturbations`), with the same streaming
metrics (:mod:`ngmpc_jax.metrics`), one scenario per distance. The paper gives no parameters for either; the defaults of ``[pi]`` and
``[pfc_o]`` in :mod:`ngmpc_jax.config` are starting points, not the paper's.

PI (discrete, positional), at sample ``k`` with ``e = r - y(k)``::

    v = kp e + I;   u = clip(v, u_min, u_max)
    clamping:          I <- I + ki Ts e, unless v is beyond a limit and e pushes it further
    back-calculation:  I <- I + Ts (ki e + kaw (u - v))

PFC-O (Richalet's predictive functional control with an observer as internal model).
The internal model is the plant model ``(Ap, Bp, Cp)`` with a predictor observer whose
gain ``L`` places ``eig(Ap - L Cp)`` at ``pfc_o.observer_poles``::

    xm(k+1) = Ap xm(k) + Bp u(k) + L (y(k) - Cp xm(k)),   ym(k) = Cp xm(k)

With a step basis function (``u`` held over the horizon) the model predicts
``ym(k+h) = Cp Ap^h xm(k) + S_h u`` with the step-response coefficient
``S_h = Cp sum_{i<h} Ap^i Bp``. The reference trajectory approaches ``r`` from the
measured output with ``lambda = exp(-3 Ts / CLRT)``; at each coincidence point ``h`` the
model must move by the trajectory's increment,
``ym(k+h) - ym(k) = (1 - lambda^h) (r - y(k))``. With one or more coincidence points, ``u``
is the least-squares solution::

    u = sum_h S_h (ym(k) + (1 - lambda^h)(r - y(k)) - Cp Ap^h xm(k)) / sum_h S_h^2

then clipped to ``[u_min, u_max]``; the observer is fed the clipped ``u``.
"""

from __future__ import annotations

from . import _x64  # noqa: F401  (float64 on)

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import metrics as _m
from . import plants
from ._soa import dot, matvec, split
from .closed_loop import _FLOAT_FIELDS, RolloutResult
from .model import Plant, step_response
from .observer import observer_gain
from .perturbations import Perturbation, PerturbationStatic, encoder_inverse, nominal_perturbation, perturbed_measure

__all__ = ["PIParams", "PFCParams", "pi_params_from_config", "pfc_params_from_config", "pfc_design",
           "baseline_rollout", "BASELINES"]

BASELINES = ("pi", "pfc-o")


class PIParams(NamedTuple):
    kp: object    # PWM counts per mm
    ki: object    # PWM counts per (mm s)
    kaw: object   # back-calculation gain, 1/s (unused with clamping)


class PFCParams(NamedTuple):
    clrt_s: object   # closed-loop response time of the reference trajectory, s
    poles: object    # (n,) observer poles of the internal model


def pi_params_from_config(cfg) -> PIParams:
    c = cfg.pi
    f = jnp.float64
    return PIParams(jnp.asarray(c.kp, f), jnp.asarray(c.ki, f), jnp.asarray(c.kaw, f))


def pfc_params_from_config(cfg) -> PFCParams:
    c = cfg.pfc_o
    return PFCParams(jnp.asarray(c.clrt_s, jnp.float64), jnp.asarray(c.observer_poles, jnp.float64))


class PFCDesign(NamedTuple):
    L: object        # (n,) observer gain
    F: object        # (H, n) rows Cp Ap^h, one per coincidence point
    S: object        # (H,) step-response coefficients S_h
    gain: object     # (H,) 1 - lambda^h


def pfc_design(plant: Plant, p: PFCParams, coincidence: tuple, Ts: float) -> PFCDesign:
    """Observer gain, free-response rows and step-response coefficients (differentiable)."""
    Ap, Bp, Cp = plant.Ap, plant.Bp, plant.Cp
    L = observer_gain(Ap, Cp, p.poles)
    lam = jnp.exp(-3.0 * Ts / p.clrt_s)
    S, F = step_response(Ap, Bp, Cp, coincidence, xp=jnp)
    hs = jnp.asarray(sorted(coincidence), Ap.dtype)
    return PFCDesign(L, F, S, 1.0 - lam**hs)


def _pi_step(p: PIParams, anti_windup: str, u_min: float, u_max: float, Ts: float, integ, y, r):
    e = r - y
    v = p.kp * e + integ
    u = jnp.clip(v, u_min, u_max)
    if anti_windup == "clamping":
        winding = ((v > u_max) & (e > 0)) | ((v < u_min) & (e < 0))
        integ = jnp.where(winding, integ, integ + p.ki * Ts * e)
    else:
        integ = integ + Ts * (p.ki * e + p.kaw * (u - v))
    return integ, u


def _pfc_step(d: PFCDesign, plant_split: Plant, u_min: float, u_max: float, xm: tuple, y, r):
    ym = dot(plant_split.Cp[0], xm)
    free = matvec(d.F, xm)
    num = 0.0
    den = 0.0
    for j in range(len(free)):
        target = ym + d.gain[j] * (r - y)
        num = num + d.S[j] * (target - free[j])
        den = den + d.S[j] * d.S[j]
    u = jnp.clip(num / den, u_min, u_max)
    Ax = matvec(plant_split.Ap, xm)
    innov = y - ym
    xm = tuple(Ax[i] + plant_split.Bp[i][0] * u + d.L[i] * innov for i in range(len(xm)))
    return xm, u


def _single(params, r, pert: Perturbation, plant: Plant, design_plant: Plant, *, kind: str, coincidence: tuple, anti_windup: str,
            u_min: float, u_max: float, steps: int, Ts: float, band: float, dtype, trajectories: bool,
            pstatic: PerturbationStatic):
    f64 = jnp.dtype(jnp.float64)
    pl = plants.prepare(plant)
    pert = pert._replace(**{f: jnp.asarray(getattr(pert, f)).astype(f64) for f in _FLOAT_FIELDS})
    inv_q = encoder_inverse(pert.encoder_mm)
    n = len(design_plant.Ap)
    ss = _m.ss_window_samples(Ts, steps)
    r = jnp.asarray(r, dtype)
    if kind == "pi":
        p = jax.tree.map(lambda x: jnp.asarray(x, dtype), params)
        c0 = jnp.zeros((), dtype)
    else:
        d = jax.tree.map(lambda x: jnp.asarray(x, dtype), pfc_design(design_plant, params, coincidence, Ts))
        c0 = tuple(jnp.zeros((), dtype) for _ in range(n))
        pm = Plant(*(split(jnp.asarray(x, dtype)) for x in design_plant))

    def body(carry, k):
        xp, c, u_prev, mc = carry
        y_rod = plants.output(pl, xp)
        y = perturbed_measure(pert, pstatic, y_rod, k, inv_q).astype(dtype)
        if kind == "pi":
            c, u = _pi_step(p, anti_windup, u_min, u_max, Ts, c, y, r)
        else:
            c, u = _pfc_step(d, pm, u_min, u_max, c, y, r)
        xp = plants.step(pl, pert, pstatic, xp, u.astype(f64))
        # Metrics are of the rod's true position, as in the NG-CMPC rollout.
        y_true = y_rod.astype(dtype)
        mc = _m.metrics_update(mc, y_true, u, u - u_prev, r, Ts=Ts, band=band, steps=steps, ss_samples=ss)
        return (xp, c, u, mc), ((y_true, u) if trajectories else None)

    init = (plants.init(pl, pstatic), c0, jnp.zeros((), dtype), _m.metrics_init(dtype))
    (_, _, _, mc), traj = jax.lax.scan(body, init, jnp.arange(steps, dtype=jnp.int32))
    exact, smooth = _m.metrics_finalize(mc, r, Ts=Ts, steps=steps, ss_samples=ss)
    ys, us = traj if trajectories else (None, None)
    return RolloutResult(exact, smooth, ys, us)


@functools.partial(jax.jit, static_argnames=("kind", "coincidence", "anti_windup", "u_min", "u_max", "steps", "Ts",
                                             "band", "dtype", "trajectories", "pstatic"))
def _rollout_jit(params, distances_mm, perturbation, plant, design_plant, *, kind, coincidence, anti_windup, u_min,
                 u_max, steps, Ts, band, dtype, trajectories, pstatic):
    fn = functools.partial(_single, design_plant=design_plant, kind=kind, coincidence=coincidence,
                           anti_windup=anti_windup, u_min=u_min, u_max=u_max, steps=steps, Ts=Ts, band=band,
                           dtype=jnp.dtype(dtype), trajectories=trajectories, pstatic=pstatic)
    plant_axis = plants.batch_axis(plant)
    return jax.vmap(fn, in_axes=(None, 0, 0, plant_axis))(params, distances_mm, perturbation, plant)


def baseline_rollout(kind: str, params, distances_mm, plant: Plant, design_plant: Plant | None = None, *, steps: int, Ts: float, band: float = 0.02,
                     u_min: float = -255.0, u_max: float = 255.0, coincidence: tuple = (10,),
                     anti_windup: str = "clamping", dtype: str = "float64", trajectories: bool = False,
                     perturbation: Perturbation | None = None,
                     perturbation_static: PerturbationStatic | None = None) -> RolloutResult:
    """Step responses under ``kind`` (``"pi"`` or ``"pfc-o"``), one per distance.

    ``perturbation`` (each leaf ``(B,)``) with ``perturbation_static`` perturbs the plant as in
    :func:`ngmpc_jax.closed_loop.rollout` (same plant path). ``plant`` may carry a leading batch
    axis (one per scenario, e.g. displaced poles); then ``design_plant``, the nominal model PFC-O
    uses as its internal model, is required (it defaults to ``plant`` otherwise).
    """
    if kind not in BASELINES:
        raise ValueError(f"kind must be one of {BASELINES}, got {kind!r}")
    f64 = jnp.float64
    params = jax.tree.map(lambda x: jnp.asarray(x, f64), params)
    dist = jnp.atleast_1d(jnp.asarray(distances_mm, f64))
    plant, design_plant = plants.canonical(plant, design_plant, dist.shape[0])
    if perturbation is None:
        nom = nominal_perturbation()
        perturbation = jax.tree.map(lambda x: jnp.broadcast_to(x, (dist.shape[0],) + x.shape), nom)
        perturbation_static = PerturbationStatic()
    elif perturbation_static is None:
        raise ValueError("perturbation_static is required with perturbation")
    return _rollout_jit(params, dist, perturbation, plant, design_plant, kind=kind,
                        coincidence=tuple(int(h) for h in coincidence), anti_windup=anti_windup, u_min=float(u_min),
                        u_max=float(u_max), steps=int(steps), Ts=float(Ts), band=float(band),
                        dtype=str(jnp.dtype(dtype)), trajectories=bool(trajectories), pstatic=perturbation_static)
