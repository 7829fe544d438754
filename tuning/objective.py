"""Objective pieces over a scenario batch: per-scenario losses and their aggregation.

Per scenario (all from :class:`ngmpc_jax.SmoothMetrics`, differentiable):
``w_itae itae + w_overshoot soft_overshoot_pct + w_settling soft_settling_s
+ w_effort effort + w_chatter chatter``.

Across scenarios:

* ``mean``;
* ``cvar`` at level ``beta``: the mean of the worst ``(1 - beta)`` fraction, in the
  Rockafellar-Uryasev form ``min_t t + E[(x - t)_+] / (1 - beta)``, evaluated at its
  minimiser ``t`` = the ``beta``-quantile (exact for the empirical distribution when
  ``(1 - beta) n`` is a whole number; the tests check it against a sorted mean);
* ``smooth_max`` at temperature ``tau``: ``tau logsumexp(x / tau)``, which lies in
  ``[max x, max x + tau log n]``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

__all__ = ["LossWeights", "scenario_loss", "aggregate"]


@dataclasses.dataclass(frozen=True)
class LossWeights:
    itae: float = 1.0
    overshoot: float = 0.1
    settling: float = 1.0
    effort: float = 0.0
    chatter: float = 0.01


def scenario_loss(smooth, w: LossWeights):
    """Per-scenario loss from the smooth metrics (each leaf ``(B,)``)."""
    return (w.itae * smooth.itae + w.overshoot * smooth.soft_overshoot_pct + w.settling * smooth.soft_settling_s
            + w.effort * smooth.effort + w.chatter * smooth.chatter)


def aggregate(x, how: str = "mean", *, beta: float = 0.9, tau: float = 0.1):
    """Aggregate per-scenario losses ``x (B,)``: ``mean``, ``cvar`` (level ``beta``) or ``smooth_max``."""
    if how == "mean":
        return jnp.mean(x)
    if how == "cvar":
        t = jax.lax.stop_gradient(jnp.quantile(x, beta))
        return t + jnp.mean(jnp.maximum(x - t, 0.0)) / (1.0 - beta)
    if how == "smooth_max":
        return tau * jax.nn.logsumexp(x / tau)
    raise ValueError(f"aggregation must be mean, cvar or smooth_max, got {how!r}")
