"""Tuning the baselines (PI, PFC-O) with the same tuner and objective as NG-CMPC.

The scenario batch (:mod:`tuning.batch`), the per-scenario loss and its aggregation
(:mod:`tuning.objective`) and the optimiser (:mod:`tuning.tuner`: clipped Adam, vmapped
restarts, plateau stop) are those of ``ngmpc tune``; only the controller differs. PI tunes
``kp`` and ``ki`` (log-scaled into :data:`BOUNDS`), PFC-O its closed-loop response time
``clrt_s``. There is no linear certification for them (the spectral-radius and ``k_nl``
margins are NG-CMPC's), so the objective has no stability penalty and every iterate counts;
an unstable candidate shows up as a large objective (it never settles).
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from ngmpc_jax.baselines import PFCParams, PIParams, baseline_rollout, pfc_params_from_config, pi_params_from_config
from ngmpc_jax.config import Config, replace

from .batch import make_batch
from .objective import aggregate, scenario_loss
from .params import log_squash, log_unsquash
from .tune import optimiser_settings
from .tuner import optimise, restart_starts

__all__ = ["BOUNDS", "BaselineOutcome", "tune_baseline"]

BOUNDS = {"pi": {"kp": (0.1, 50.0), "ki": (0.01, 50.0)}, "pfc-o": {"clrt_s": (0.05, 5.0)}}


def _to_phys(theta: dict, bounds: dict) -> dict:
    return {k: log_squash(theta[k], lo, hi) for k, (lo, hi) in bounds.items()}


def _to_theta(values: dict, bounds: dict) -> dict:
    """Starting values clipped just inside the bounds, then unsquashed."""
    out = {}
    for k, (lo, hi) in bounds.items():
        x = float(np.clip(values[k], lo * (hi / lo) ** 1e-6, hi * (lo / hi) ** 1e-6))
        out[k] = log_unsquash(jnp.asarray(x), lo, hi)
    return out


@dataclasses.dataclass
class BaselineOutcome:
    kind: str
    start: dict
    tuned: dict
    loss_start: float
    loss_tuned: float
    history: list           # (step, loss, values...) of the winning restart
    names: list
    tuned_config: Config
    wall_s: float
    steps_run: int


def tune_baseline(cfg: Config, kind: str, *, progress: bool = True) -> BaselineOutcome:
    t0 = time.perf_counter()
    bounds = BOUNDS[kind]
    t = cfg.tuning
    batch = make_batch(cfg, t.n_plants, t.seed)
    data = batch.data()
    base = pi_params_from_config(cfg) if kind == "pi" else pfc_params_from_config(cfg)
    start = {k: float(getattr(base, k)) for k in bounds}

    def params(theta):
        v = _to_phys(theta, bounds)
        return base._replace(**v)

    def loss(theta, d):
        res = baseline_rollout(kind, params(theta), d["distances_mm"], d["plant"], d["design_plant"], steps=cfg.steps,
                               Ts=cfg.plant.Ts, band=cfg.experiment.settling_band, u_min=cfg.mpc.u_min,
                               u_max=cfg.mpc.u_max, coincidence=cfg.pfc_o.coincidence, anti_windup=cfg.pi.anti_windup,
                               dtype=t.dtype, perturbation=d["perturbation"], perturbation_static=batch.pstatic)
        per = scenario_loss(res.smooth, t.weights).astype(jnp.float64)
        value = aggregate(per, t.aggregation, beta=t.cvar_beta, tau=t.smooth_max_tau)
        return value, value

    s = optimiser_settings(cfg)
    theta0 = restart_starts(_to_theta(start, bounds), s.restarts, s.restart_spread, t.seed)
    res = optimise(loss, theta0, data, s, certified=lambda aux: jnp.isfinite(aux), progress=progress)
    tuned = {k: float(v) for k, v in _to_phys(res.theta, bounds).items()}
    f = jax.jit(loss)
    l0 = float(f(_to_theta(start, bounds), data)[0])
    names = list(bounds)
    hist = []
    for h in res.history:
        vals = _to_phys({k: jnp.asarray(h["theta"][k][res.restart]) for k in names}, bounds)
        hist.append([h["step"], float(h["loss"][res.restart])] + [float(vals[k]) for k in names])
    sec = "pi" if kind == "pi" else "pfc_o"
    tuned_cfg = replace(cfg, {f"{sec}.{k}": v for k, v in tuned.items()})
    return BaselineOutcome(kind, start, tuned, l0, res.loss, hist, names, tuned_cfg, time.perf_counter() - t0,
                           res.steps_run)
