"""Robustness Monte Carlo: N perturbed plants x all configured distances, chunked and sharded.

Each scenario is one draw of :mod:`tuning.scenarios` run at every distance of
``experiment.distances_mm``. A scenario fails if, at any distance, the loop is
``unstable`` (the linearised loop with that plant's gain, poles and delay fails
the Jury test), ``non_finite``, ``not_settled`` (still outside the settling band
at the end), ``overshoot`` (above ``montecarlo.overshoot_limit_pct``) or
``constraint_violated`` (``|u| > u_max``) or ``hunting`` (a limit cycle: the rod's
peak-to-peak over the last second above ``montecarlo.hunting_limit_mm``). A scenario can
have several reasons.
Metrics percentiles are over all (scenario, distance) pairs with finite values.

Chunks of ``montecarlo.chunk_size`` scenarios keep memory bounded; each chunk's
batch (chunk x distances) is sharded over all devices by the rollout.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from ngmpc_jax.baselines import BASELINES, baseline_rollout
from ngmpc_jax.config import Config
from ngmpc_jax.design import make_design, static_from_config
from ngmpc_jax.closed_loop import rollout
from ngmpc_jax.metrics import METRIC_NAMES
from ngmpc_jax.model import plant_from_config
from ngmpc_jax.stability import perturbed_loop_stable

from ngmpc_jax.scenarios import (ScenarioSet, draw_scenarios, linear_plants, perturbation_arrays,
                                 perturbation_static, simulated_plant)

__all__ = ["MonteCarloResult", "run_montecarlo", "summarise", "FAILURE_REASONS"]

FAILURE_REASONS = ("unstable", "not_settled", "non_finite", "overshoot", "constraint_violated", "hunting")


@dataclasses.dataclass
class MonteCarloResult:
    scenarios: ScenarioSet
    distances_mm: np.ndarray
    metrics: dict            # name -> (n, n_dist) float64
    reasons: dict            # reason -> (n,) bool
    envelope: dict           # distance -> (t, p5, p50, p95) arrays, from the first scenarios
    wall_s: float
    devices: int
    steps: int


def _run_chunk(cfg, params, scen, offset, dist, pstatic, trajectories=False, controller="ng-cmpc"):
    n_dist = dist.size
    pert = jax.tree.map(lambda x: jnp.repeat(x, n_dist, axis=0), perturbation_arrays(scen, offset))
    if controller in BASELINES:
        return baseline_rollout(controller, params, jnp.asarray(np.tile(dist, scen.n)), simulated_plant(cfg, scen, n_dist),
                                plant_from_config(cfg.plant), steps=cfg.steps, Ts=cfg.plant.Ts,
                                band=cfg.experiment.settling_band, u_min=cfg.mpc.u_min, u_max=cfg.mpc.u_max,
                                coincidence=cfg.pfc_o.coincidence, anti_windup=cfg.pi.anti_windup,
                                dtype=cfg.montecarlo.dtype, trajectories=trajectories, perturbation=pert,
                                perturbation_static=pstatic)
    return rollout(params, jnp.asarray(np.tile(dist, scen.n)), simulated_plant(cfg, scen, n_dist),
                   plant_from_config(cfg.plant), static=static_from_config(cfg), steps=cfg.steps,
                   Ts=cfg.plant.Ts, band=cfg.experiment.settling_band, dtype=cfg.montecarlo.dtype,
                   trajectories=trajectories, perturbation=pert, perturbation_static=pstatic, smooth=False)


def run_montecarlo(cfg: Config, params, n: int, seed: int, *, progress: bool = True,
                   controller: str = "ng-cmpc") -> MonteCarloResult:
    """Run ``n`` perturbed scenarios at every configured distance.

    ``controller`` ``"pi"`` or ``"pfc-o"`` runs a baseline of :mod:`ngmpc_jax.baselines` (``params``
    its PIParams or PFCParams); the linear ``unstable`` check (a Jury test of the NG-CMPC
    loop) does not apply to them, nor to the physics plant (``plant.kind = "physics"``), and
    is reported false there: an unstable loop shows up as ``not_settled``, ``hunting`` or
    ``non_finite``.
    """
    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    scen = draw_scenarios(cfg, n, seed)
    pstatic = perturbation_static(cfg, scen)
    dist = np.asarray(cfg.experiment.distances_mm, np.float64)
    n_dist = dist.size
    metrics = {name: np.empty((n, n_dist)) for name in METRIC_NAMES}
    chunk = cfg.montecarlo.chunk_size
    with tqdm(total=n, desc="montecarlo", unit="scenario", disable=not progress, leave=False) as bar:
        for start in range(0, n, chunk):
            stop = min(n, start + chunk)
            res = _run_chunk(cfg, params, scen.slice(start, stop), start, dist, pstatic, controller=controller)
            for name in METRIC_NAMES:
                metrics[name][start:stop] = np.asarray(getattr(res.metrics, name), np.float64).reshape(-1, n_dist)
            bar.update(stop - start)

    if controller in BASELINES or cfg.plant.kind == "physics":
        stable = np.ones(n, bool)
    else:
        design = make_design(plant_from_config(cfg.plant), params, static_from_config(cfg))
        stable = perturbed_loop_stable(design, *linear_plants(cfg, scen))
    finite = np.all([np.isfinite(metrics[m]) for m in ("overshoot_pct", "steady_state_error_mm", "max_abs_u_pwm")],
                    axis=0).all(axis=1)
    reasons = {
        "unstable": ~stable,
        "not_settled": np.isnan(metrics["settling_time_s"]).any(axis=1),
        "non_finite": ~finite,
        "overshoot": (metrics["overshoot_pct"] > cfg.montecarlo.overshoot_limit_pct).any(axis=1),
        # exact: the controller clips u itself, so even float32 never passes the limit as float32 holds it
        "constraint_violated": (metrics["max_abs_u_pwm"] > np.asarray(max(abs(cfg.mpc.u_min), abs(cfg.mpc.u_max)),
                                                                       metrics["max_abs_u_pwm"].dtype)).any(axis=1),
        "hunting": (metrics["peak_to_peak_mm"] > cfg.montecarlo.hunting_limit_mm).any(axis=1),
    }

    envelope = {}
    n_env = min(n, cfg.montecarlo.envelope_scenarios)
    if n_env:
        res = _run_chunk(cfg, params, scen.slice(0, n_env), 0, dist, pstatic, trajectories=True, controller=controller)
        ys = np.asarray(res.ys, np.float64).reshape(n_env, n_dist, -1)
        t = np.arange(ys.shape[-1]) * cfg.plant.Ts
        for j, r in enumerate(dist):
            p5, p50, p95 = np.percentile(ys[:, j], [5, 50, 95], axis=0)
            envelope[float(r)] = (t, p5, p50, p95)
    return MonteCarloResult(scen, dist, metrics, reasons, envelope, time.perf_counter() - t0, len(jax.devices()),
                            cfg.steps)


def _stats(x: np.ndarray) -> dict:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"p5": None, "p50": None, "p95": None, "mean": None, "max": None, "n": 0}
    p5, p50, p95 = np.percentile(x, [5, 50, 95])
    return {"p5": float(p5), "p50": float(p50), "p95": float(p95), "mean": float(np.mean(x)),
            "max": float(np.max(x)), "n": int(x.size)}


def summarise(res: MonteCarloResult, *, controller: str, config: str, package_version: str) -> dict:
    """The JSON summary (keys fixed by the Monte Carlo issue; timing and provenance apart)."""
    failed = np.any([res.reasons[k] for k in FAILURE_REASONS], axis=0)
    return {
        "n_scenarios": int(res.scenarios.n),
        "seed": int(res.scenarios.seed),
        "devices": int(res.devices),
        "controller": controller,
        "distances_mm": [float(x) for x in res.distances_mm],
        "failure_rate": float(np.mean(failed)) if res.scenarios.n else 0.0,
        "failures": {k: int(np.sum(res.reasons[k])) for k in FAILURE_REASONS},
        "metrics": {name: _stats(res.metrics[name]) for name in METRIC_NAMES},
        "timing": {"wall_s": res.wall_s,
                   "scenario_steps_per_s": res.scenarios.n * res.distances_mm.size * res.steps / max(res.wall_s, 1e-9)},
        "provenance": {"config": config, "package_version": package_version,
                       "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())},
    }


def scenarios_csv(res: MonteCarloResult) -> str:
    """One row per scenario: its perturbation values, metrics per distance, and failure reasons."""
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    fams = list(res.scenarios.values)
    cols = [f"{m}@{d:g}" for d in res.distances_mm for m in METRIC_NAMES]
    w.writerow(["scenario"] + fams + ["plant_max_pole"] + cols + ["failed"] + list(FAILURE_REASONS))
    failed = np.any([res.reasons[k] for k in FAILURE_REASONS], axis=0)
    for i in range(res.scenarios.n):
        row = [i] + [repr(float(res.scenarios.values[f][i])) for f in fams] + [repr(float(res.scenarios.plant_max_pole[i]))]
        row += [repr(float(res.metrics[m][i, j])) for j in range(res.distances_mm.size) for m in METRIC_NAMES]
        row += [int(failed[i])] + [int(res.reasons[k][i]) for k in FAILURE_REASONS]
        w.writerow(row)
    return buf.getvalue()
