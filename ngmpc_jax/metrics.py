"""Step-response metrics: exact (for reports) and smooth surrogates (for tuning).

Sample ``k`` is at ``t_k = k Ts``; the reference is a step ``r > 0`` at ``k = 0``.
Definitions (exact, used everywhere a number is reported):

* rise time ``t_r``: from the first crossing of ``0.1 r`` to the first crossing
  of ``0.9 r``, each crossing time found by linear interpolation between the two
  samples around it; ``nan`` (JSON ``null``) if ``0.9 r`` is never reached;
* settling time ``t_s``: the time of the first sample after the last one outside
  ``r +- band r`` (``band = 0.02``); ``0`` if never outside, ``nan`` if still
  outside at the last sample;
* overshoot ``OS = max(0, (max_k y - r) / r) * 100`` in %;
* steady-state error ``e_ss``: mean of ``|y - r|`` over the last 1 s (mm);
* ``max_abs_u_pwm``: ``max_k |u(k)|``;
* ``peak_to_peak_mm``: ``max - min`` of ``y`` over the last 1 s (the same window as ``e_ss``):
  a limit cycle (stick-slip hunting around the target) shows here while ``e_ss`` may be small.

All six stream: :func:`metrics_init` / :func:`metrics_update` keep a small
carry (no ``(T,)`` arrays) and :func:`metrics_finalize` turns it into
:class:`StepMetrics`. :func:`step_metrics_np` computes the same numbers from
stored trajectories with NumPy, independently.

Smooth surrogates (differentiable almost everywhere, for tuning), also streamed:

* ``itae``: ``sum_k t_k |y_k - r| / r Ts`` with ``|x| ~ sqrt(x^2 + eps^2)``;
* ``soft_overshoot_pct``: ``softplus_tau(smoothmax_k (y_k - r) / r * 100)``,
  smooth max by a streaming log-sum-exp at temperature ``tau`` (%);
* ``soft_settling_s``: ``sum_k Ts sigmoid((|y_k - r| / r - band) / w)``, the
  time spent outside the band, a smooth stand-in for ``t_s``;
* ``effort``: mean ``(u / 255)^2``; ``chatter``: mean ``(du / 255)^2``;
* ``ss_rms_mm``: ``sqrt(mean (y - r)^2 + eps^2)`` over the last 1 s (``e_ss``'s window, mm): the
  error energy a limit cycle (hunting) or a stuck offset keeps there.
"""

from __future__ import annotations

from . import _x64  # noqa: F401  (float64 on)

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .config import ExperimentConfig, default_of
from .limits import PWM_LIMIT

__all__ = [
    "StepMetrics",
    "SmoothMetrics",
    "MetricsCarry",
    "metrics_init",
    "metrics_update",
    "metrics_finalize",
    "step_metrics_np",
    "move_metrics",
    "METRIC_NAMES",
    "FAILURE_REASONS",
    "failure_reasons",
]

METRIC_NAMES = ("rise_time_s", "settling_time_s", "overshoot_pct", "steady_state_error_mm", "max_abs_u_pwm",
                "peak_to_peak_mm")

_SOFT_TAU_PCT = 0.5     # temperature of the smooth max / softplus, in % overshoot
_SOFT_BAND_W = 0.002    # width of the band sigmoid, as a fraction of r
_ABS_EPS = 1e-3         # smoothing of |e| / r in ITAE
_RMS_EPS_MM = 1e-3      # smoothing of the steady-state RMS error at 0 (mm)


class StepMetrics(NamedTuple):
    rise_time_s: object
    settling_time_s: object
    overshoot_pct: object
    steady_state_error_mm: object
    max_abs_u_pwm: object
    peak_to_peak_mm: object


class SmoothMetrics(NamedTuple):
    itae: object
    soft_overshoot_pct: object
    soft_settling_s: object
    effort: object
    chatter: object
    ss_rms_mm: object = 0.0   # sqrt(mean (y - r)^2 + eps^2) over the last second: hunting, smoothly


class MetricsCarry(NamedTuple):
    k: object            # current sample index (int32)
    y_prev: object
    t10: object          # first crossing time of 0.1 r, -1 until found
    t90: object
    last_outside: object # last sample index outside the band, -1 if none (int32)
    y_max: object
    ess_sum: object
    u_absmax: object
    ss_max: object       # max and min of y over the steady-state window
    ss_min: object
    itae: object
    lse_max: object      # streaming log-sum-exp: running max and scaled sum
    lse_sum: object
    soft_settle: object
    effort: object
    chatter: object
    ss_sq: object = 0.0  # sum of (y - r)^2 over the steady-state window


def metrics_init(dtype) -> MetricsCarry:
    z = jnp.zeros((), dtype)
    i = jnp.zeros((), jnp.int32)
    return MetricsCarry(k=i, y_prev=z, t10=z - 1, t90=z - 1, last_outside=i - 1,
                        y_max=z - jnp.inf, ess_sum=z, u_absmax=z, ss_max=z - jnp.inf, ss_min=z + jnp.inf, itae=z,
                        lse_max=z - jnp.inf, lse_sum=z, soft_settle=z, effort=z, chatter=z, ss_sq=z)


def _crossing(t_found, level, y_prev, y, k, Ts):
    """Update a first-crossing time with linear interpolation between samples."""
    hit = (t_found < 0) & (y >= level)
    dy = y - y_prev
    frac = jnp.where(dy > 0, (level - y_prev) / jnp.where(dy > 0, dy, 1.0), 0.0)
    t = jnp.where(k == 0, 0.0, (k - 1 + frac) * Ts)
    return jnp.where(hit, t, t_found)


def metrics_update(c: MetricsCarry, y, u, du, r, *, Ts: float, band: float,
                   steps: int, ss_samples: int, smooth: bool = True) -> MetricsCarry:
    """Fold sample ``k = c.k`` with output ``y``, input ``u`` and increment ``du`` into the carry.

    ``smooth=False`` leaves the smooth surrogates at zero (they cost transcendentals per sample).
    """
    dt = jnp.asarray(Ts, y.dtype)
    k = c.k
    kf = k.astype(y.dtype)
    err = y - r
    rel = err / r
    outside = jnp.abs(err) > band * r
    in_ss = k >= steps - ss_samples
    exact = dict(
        k=k + 1,
        y_prev=y,
        t10=_crossing(c.t10, 0.1 * r, c.y_prev, y, kf, dt),
        t90=_crossing(c.t90, 0.9 * r, c.y_prev, y, kf, dt),
        last_outside=jnp.where(outside, k, c.last_outside),
        y_max=jnp.maximum(c.y_max, y),
        ess_sum=c.ess_sum + jnp.where(in_ss, jnp.abs(err), 0.0),
        u_absmax=jnp.maximum(c.u_absmax, jnp.abs(u)),
        ss_max=jnp.where(in_ss, jnp.maximum(c.ss_max, y), c.ss_max),
        ss_min=jnp.where(in_ss, jnp.minimum(c.ss_min, y), c.ss_min),
    )
    if not smooth:
        return c._replace(**exact)
    tau = _SOFT_TAU_PCT
    v = rel * (100.0 / tau)
    new_max = jnp.maximum(c.lse_max, v)
    lse_sum = c.lse_sum * jnp.exp(c.lse_max - new_max) + jnp.exp(v - new_max)
    return MetricsCarry(
        **exact,
        itae=c.itae + kf * dt * jnp.sqrt(rel * rel + _ABS_EPS**2) * dt,
        lse_max=new_max,
        lse_sum=lse_sum,
        soft_settle=c.soft_settle + dt * jax.nn.sigmoid((jnp.abs(rel) - band) / _SOFT_BAND_W),
        effort=c.effort + (u / PWM_LIMIT) ** 2,
        chatter=c.chatter + (du / PWM_LIMIT) ** 2,
        ss_sq=c.ss_sq + jnp.where(in_ss, err * err, 0.0),
    )


def metrics_finalize(c: MetricsCarry, r, *, Ts: float, steps: int, ss_samples: int, smooth: bool = True):
    """``(StepMetrics, SmoothMetrics)`` from the final carry (``nan`` marks 'never')."""
    nan = jnp.asarray(jnp.nan, c.y_max.dtype)
    rise = jnp.where((c.t10 >= 0) & (c.t90 >= 0), c.t90 - c.t10, nan)
    settle = jnp.where(c.last_outside >= steps - 1, nan, (c.last_outside + 1).astype(c.y_max.dtype) * Ts)
    overshoot = jnp.maximum(0.0, (c.y_max - r) / r) * 100.0
    ess = c.ess_sum / ss_samples
    tau = _SOFT_TAU_PCT
    smooth_max_pct = tau * (c.lse_max + jnp.log(c.lse_sum))
    soft_os = tau * jax.nn.softplus(smooth_max_pct / tau)
    exact = StepMetrics(rise, settle, overshoot, ess, c.u_absmax, c.ss_max - c.ss_min)
    # (smooth=False streams no smooth surrogate: every one is 0, this one too)
    ss_rms = jnp.sqrt(c.ss_sq / ss_samples + _RMS_EPS_MM**2) if smooth else jnp.zeros_like(c.ss_sq)
    smooth = SmoothMetrics(c.itae, soft_os, c.soft_settle, c.effort / steps, c.chatter / steps, ss_rms)
    return exact, smooth


def ss_window_samples(Ts: float, steps: int, window_s: float = 1.0) -> int:
    """Samples in the steady-state window (last ``window_s`` seconds, at least 1)."""
    return max(1, min(steps, int(round(window_s / Ts))))


def _first_crossing_np(y: np.ndarray, level: float, Ts: float) -> float:
    idx = np.nonzero(y >= level)[0]
    if idx.size == 0:
        return math.nan
    k = int(idx[0])
    if k == 0:
        return 0.0
    y0, y1 = y[k - 1], y[k]
    return (k - 1 + (level - y0) / (y1 - y0)) * Ts


def step_metrics_np(y, u, r: float, Ts: float, band: float = default_of(ExperimentConfig, "settling_band"),
                    window_s: float = 1.0) -> dict:
    """The exact metrics from stored trajectories ``y (T,)``, ``u (T,)`` with NumPy."""
    y = np.asarray(y, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    T = y.shape[0]
    t10 = _first_crossing_np(y, 0.1 * r, Ts)
    t90 = _first_crossing_np(y, 0.9 * r, Ts)
    outside = np.nonzero(np.abs(y - r) > band * r)[0]
    if outside.size == 0:
        ts = 0.0
    elif outside[-1] == T - 1:
        ts = math.nan
    else:
        ts = (outside[-1] + 1) * Ts
    n_ss = ss_window_samples(Ts, T, window_s)
    return {
        "rise_time_s": t90 - t10,
        "settling_time_s": ts,
        "overshoot_pct": max(0.0, (float(y.max()) - r) / r) * 100.0,
        "steady_state_error_mm": float(np.mean(np.abs(y[-n_ss:] - r))),
        "max_abs_u_pwm": float(np.max(np.abs(u))),
        "peak_to_peak_mm": float(np.ptp(y[-n_ss:])),
    }


def move_metrics(y, u, r: float, y0: float, Ts: float, band: float) -> dict:
    """The exact step metrics of a logged move from ``y0`` to ``r`` in its own direction (those of
    the closed-loop rollout: a retract move is scored as the extending move it mirrors)."""
    sgn = 1.0 if r >= y0 else -1.0
    return step_metrics_np(sgn * (np.asarray(y) - y0), u, sgn * (r - y0), Ts, band)


# ---------------------------------------------------------------------------------------------
# Failure: one definition for the Monte Carlo, the grid search and the reports
# ---------------------------------------------------------------------------------------------

FAILURE_REASONS = ("unstable", "not_settled", "non_finite", "overshoot", "constraint_violated", "hunting")


def failure_reasons(m, *, overshoot_limit_pct: float, u_limit: float, hunting_limit_mm: float, unstable=None, xp=np):
    """Why each step response failed: a dict of boolean arrays shaped like the metrics.

    ``m`` maps metric names to arrays (:class:`StepMetrics` fields or a dict, NumPy or JAX
    with ``xp=jnp``). A response fails if it is

    * ``unstable``: given by the caller (a Jury test of the linearised loop), else False;
    * ``not_settled``: still outside the settling band at the end;
    * ``non_finite``: a non-finite overshoot, steady-state error or ``max |u|``;
    * ``overshoot``: above ``overshoot_limit_pct``;
    * ``constraint_violated``: ``max |u|`` above ``u_limit``, compared exactly in the metrics'
      own dtype (the controller clips ``u`` itself, so not even float32 rounding passes it);
    * ``hunting``: peak-to-peak of the rod over the last second above ``hunting_limit_mm``.

    A response can fail for several reasons.
    """
    get = (lambda k: getattr(m, k)) if hasattr(m, "_fields") else (lambda k: m[k])
    u = get("max_abs_u_pwm")
    finite = xp.isfinite(get("overshoot_pct")) & xp.isfinite(get("steady_state_error_mm")) & xp.isfinite(u)
    out = {"unstable": xp.zeros(xp.shape(u), bool) if unstable is None else unstable,
           "not_settled": xp.isnan(get("settling_time_s")),
           "non_finite": ~finite,
           "overshoot": get("overshoot_pct") > overshoot_limit_pct,
           "constraint_violated": u > xp.asarray(u_limit, u.dtype),
           "hunting": get("peak_to_peak_mm") > hunting_limit_mm}
    return {k: out[k] for k in FAILURE_REASONS}
