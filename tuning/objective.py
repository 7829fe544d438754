"""The tuning objective over a scenario batch: per-scenario losses, aggregation, penalties.

Per scenario (from :class:`ngmpc_jax.SmoothMetrics`, differentiable):
``w_itae itae + w_overshoot soft_overshoot_pct + w_settling soft_settling_s
+ w_effort effort + w_chatter chatter + w_hunting ss_rms_mm`` (the last: the RMS error over the last
second, mm, which a stick-slip limit cycle keeps up; the tuning batch's LuGre friction can stick).

Across scenarios (:func:`aggregate`):

* ``mean``;
* ``cvar`` at level ``beta``: the mean of the worst ``(1 - beta)`` fraction of the
  empirical distribution, ``(sum of the m largest + frac x_(next)) / ((1 - beta) n)`` with
  ``(1 - beta) n = m + frac``; this is the Rockafellar-Uryasev
  ``min_t t + E[(x - t)_+] / (1 - beta)`` evaluated exactly, and, being a weighted sum of
  sorted values, its gradient is exact wherever no two scenario losses tie (a plug-in
  ``t`` from an interpolated quantile with ``stop_gradient`` is not a minimiser and
  biases the gradient);
* ``smooth_max`` at temperature ``tau``: ``tau logsumexp(x / tau)``, which lies in
  ``[max x, max x + tau log n]``.

Terms of the parameters alone (the nominal linear loop, no rollout):

* measurement-noise sensitivity :func:`noise_gain`: the H2 norm from white measurement
  noise (mm) to the valve command ``u`` (PWM counts) of the nominal linear loop at
  ``k_nl = 1``. Times the noise standard deviation it is the standard deviation of ``u``
  the noise causes. Fast observer poles track faster and pass more noise to the valves;
  the term is ``w_noise 100 sigma H2 / 255``, the
  noise-driven command standard deviation in % of full scale. (Noisy scenarios in the batch add the
  same effect through ``chatter``; this term measures it without sampling error.)
* robust stability :func:`robust_radius`: the largest spectral radius of the batch's
  linearised perturbed loops (each plant's gain, poles and delay; the Monte Carlo's Jury
  test), penalised like the nominal radius (same weight and margin). Without it the tuner
  drove R to its lower bound and left 1.8 % of held-out plants (16 % of plants 1.5x outside
  the training ranges) linearly unstable, where Table 1's gains left none.
* stability :func:`stability_radii`: the spectral radius of the nominal loop at
  ``k_nl = 1`` and at ``k_nl = (1 + knl_margin) k_nl(e_max)``. By the separation
  principle (:mod:`ngmpc_jax.stability`) it is ``max(rho(A - B K_g), max |poles|)``, so
  only the 4x4 regulator block is decomposed (its eigenvalues are well separated for
  the designs here, so their derivatives are well conditioned, unlike the clustered
  observer poles, which enter directly). The penalty is
  ``w_stability [(rho_1 - (1 - margin))_+^2 + (rho_knl - (1 - margin))_+^2] / margin^2``,
  zero inside the certified region and quadratic outside it.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ngmpc_jax.config import TuningConfig, TuningWeights, nominal, view
from ngmpc_jax.nonlinear_gain import k_nl_max
from ngmpc_jax.stability import spectral_radius

__all__ = ["LossWeights", "ObjectiveSettings", "Terms", "scenario_loss", "aggregate", "noise_gain",
           "stability_radii", "stability_penalty", "robust_radius", "AGGREGATIONS"]

AGGREGATIONS = ("mean", "cvar", "smooth_max")


# The weights are the config's [tuning.weights] (one definition, with its defaults and checks).
LossWeights = TuningWeights


# The objective's fields of the config's TuningConfig (its defaults, rules and meanings; no copies),
# and the measurement noise of the noise term (encoder included; default: the family's nominal value).
# ObjectiveSettings.from_config(cfg.tuning, noise_std_mm=...) picks them from a validated config.
ObjectiveSettings = view("ObjectiveSettings", TuningConfig, (
    "weights", "aggregation", "cvar_beta", "smooth_max_tau", "spectral_radius_margin", "knl_margin"),
    extra=(("noise_std_mm", float, dataclasses.field(default=float(nominal("noise_std_mm")))),),
    module=__name__, doc="How per-scenario losses become one number, and the certification margins.")


class Terms(NamedTuple):
    """The objective's parts (scalars), for histories and reports."""

    loss: object
    performance: object      # aggregated scenario losses
    noise: object            # w_noise 100 sigma H2 / 255
    penalty: object          # w_stability * stability penalty
    rho: object              # nominal spectral radius at k_nl = 1
    rho_knl: object          # at (1 + knl_margin) k_nl(e_max)
    noise_u_std_pwm: object  # sigma H2
    rho_robust: object = 0.0  # the largest over the batch's linearised perturbed loops (0: not computed)


def scenario_loss(smooth, w: LossWeights):
    """Per-scenario loss from the smooth metrics (each leaf ``(B,)``)."""
    return (w.itae * smooth.itae + w.overshoot * smooth.soft_overshoot_pct + w.settling * smooth.soft_settling_s
            + w.effort * smooth.effort + w.chatter * smooth.chatter + w.hunting * smooth.ss_rms_mm)


def aggregate(x, how: str = "mean", *, beta: float = 0.9, tau: float = 0.1):
    """Aggregate per-scenario losses ``x (B,)``: ``mean``, ``cvar`` (level ``beta``) or ``smooth_max``."""
    if how == "mean":
        return jnp.mean(x)
    if how == "cvar":
        n = x.shape[0]
        tail = (1.0 - beta) * n
        m = int(np.floor(tail + 1e-9))
        frac = tail - m
        xs = jnp.sort(x)[::-1]
        w = np.zeros(n)
        w[:m] = 1.0
        if m < n:
            w[m] = frac
        return jnp.dot(xs, jnp.asarray(w / tail, x.dtype))
    if how == "smooth_max":
        return tau * jax.nn.logsumexp(x / tau)
    raise ValueError(f"aggregation must be mean, cvar or smooth_max, got {how!r}")


def _regulator(design, g):
    K = design.K_mpc * jnp.concatenate([jnp.ones_like(design.K_mpc[:-1]), jnp.reshape(g, (1,))])
    return design.A - design.B @ K[None, :]


def stability_radii(design, params, knl_margin: float):
    """``(rho at k_nl = 1, rho at k_nl = (1 + knl_margin) k_nl(e_max))`` of the nominal loop."""
    obs = jnp.max(jnp.abs(params.poles))

    def rho(g):
        return jnp.maximum(spectral_radius(_regulator(design, g)), obs)

    return rho(jnp.asarray(1.0, design.A.dtype)), rho((1.0 + knl_margin) * k_nl_max(params.k, params.e_max))


def robust_radius(design, linear: dict, max_delay: int):
    """The largest spectral radius over the batch's linearised perturbed loops (gain, poles and
    delay of each plant, the nominal controller at ``k_nl = 1``): the Monte Carlo's Jury test
    (``unstable``), as a number the objective can keep below the margin. Physics plants: 0."""
    from ngmpc_jax.design_np import delayed_loop_matrix

    def rho(Ap, Bp, Cp, gain, delay):
        M = delayed_loop_matrix(Ap, Bp, Cp, design.A, design.B, design.C, design.K_mpc, design.K_obs, gain, delay,
                                max_delay, xp=jnp)
        return spectral_radius(M)

    return jnp.max(jax.vmap(rho)(linear["Ap"], linear["Bp"], linear["Cp"], linear["gain"], linear["delay"]))


def stability_penalty(rho, rho_knl, margin: float):
    lim = 1.0 - margin
    return (jnp.maximum(rho - lim, 0.0) ** 2 + jnp.maximum(rho_knl - lim, 0.0) ** 2) / margin**2


def noise_gain(plant, design, *, doublings: int = 12):
    """H2 norm from measurement noise (mm) to ``u`` (PWM counts) of the nominal loop at ``k_nl = 1``.

    In the coordinates of :func:`ngmpc_jax.stability.closed_loop_matrix`,
    ``z(k+1) = Acl z(k) + E v(k)`` with ``E = [0; K_obs; 0]`` (the noise enters through the
    observer's innovation) and ``u(k) = c z(k)`` with ``c = Acl[-1]``, so
    ``H2^2 = sum_i (c Acl^i E)^2 = c X c^T`` with the Gramian ``X = sum_i Acl^i E E^T Acl^iT``,
    summed by doubling (``X <- X + A X A^T``, ``A <- A^2``): ``2^doublings`` terms.
    """
    from ngmpc_jax.stability import closed_loop_matrix

    Acl = closed_loop_matrix(plant, design, 1.0)
    n = plant.Ap.shape[0]
    E = jnp.concatenate([jnp.zeros((n,), Acl.dtype), design.K_obs, jnp.zeros((1,), Acl.dtype)])
    X = jnp.outer(E, E)
    A = Acl
    for _ in range(doublings):
        X = X + A @ X @ A.T
        A = A @ A
    c = Acl[-1]
    return jnp.sqrt(c @ X @ c)
