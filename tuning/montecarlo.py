"""Robustness Monte Carlo: N perturbed plants x all configured distances, chunked and sharded.

Each scenario is one draw of :mod:`tuning.scenarios` run at every distance of
``experiment.distances_mm``. A scenario fails if, at any distance, the loop is
``unstable`` (the linearised loop with that plant's gain, poles and delay fails
the Jury test), ``non_finite``, ``not_settled`` (still outside the settling band
at the end), ``overshoot`` (above ``montecarlo.overshoot_limit_pct``) or
``constraint_violated`` (``|u| > u_max``) or ``hunting`` (a limit cycle: the rod's
peak-to-peak over the last second above ``montecarlo.hunting_limit_mm``). A scenario can
have several reasons.
Metrics percentiles are over all (scenario, distance) pairs with finite values (``metrics``, pooled
over the distances) and per distance (``metrics_by_distance``). Values computed in float32
(``montecarlo.dtype``) are written to 6 significant digits, float32's precision.

Chunks of at most ``montecarlo.chunk_size`` scenarios, all of one size, keep memory bounded; each chunk's
batch (chunk x distances) is sharded over all devices by the rollout. In a multi-process
run (``ngmpc montecarlo --distributed``, :mod:`ngmpc_jax.distributed`) every process draws
the same scenarios, computes its devices' share of each chunk, and receives the whole
chunk's results from the rollout (gathered across processes) before they become NumPy
arrays; the numbers are those of one process.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from ngmpc_jax import controllers
from ngmpc_jax.closed_loop import rollout
from ngmpc_jax.config import Config
from ngmpc_jax.experiment import gains_label
from ngmpc_jax.loop import LoopSpec, experiment_rows
from ngmpc_jax.metrics import FAILURE_REASONS, METRIC_NAMES, failure_reasons
from ngmpc_jax.model import plant_from_config
from ngmpc_jax.stability import perturbed_loop_stable

from ngmpc_jax.scenarios import (ScenarioSet, chunks, distance_labels, draw_scenarios, linear_plants,
                                 perturbation_arrays, perturbation_static, simulated_plant)

__all__ = ["MonteCarloResult", "chunks", "run_montecarlo", "summarise", "FAILURE_REASONS", "scenarios_csv", "write_outputs",
           "summary_line", "shown"]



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
    dtype: str = "float64"   # the controller arithmetic of the metrics (montecarlo.dtype)
    plant_kind: str = "arx"
    processes: int = 1


def _run_chunk(cfg, loop, params, scen, offset, pstatic):
    refs, start, rows, _ = experiment_rows(cfg)
    pert = jax.tree.map(lambda x: jnp.repeat(x, rows, axis=0), perturbation_arrays(scen, offset))
    return rollout(loop, params, jnp.asarray(np.tile(refs, scen.n)), simulated_plant(cfg, scen, rows),
                   plant_from_config(cfg.plant), perturbation=pert, perturbation_static=pstatic, start_mm=start)


def step_distances(cfg) -> np.ndarray:
    """The moves the Monte Carlo scores, one column each: ``experiment.distances_mm``, or the
    moves of ``experiment.profile`` (each from the reference before it)."""
    if not cfg.experiment.profile:
        return np.asarray(cfg.experiment.distances_mm, np.float64)
    r = np.asarray([p[1] for p in cfg.experiment.profile], np.float64)
    return np.diff(np.r_[cfg.experiment.start_mm, r])


def run_montecarlo(cfg: Config, params, n: int, seed: int, *, progress: bool = True,
                   controller: str = "ng-cmpc", log=None) -> MonteCarloResult:
    """Run ``n`` perturbed scenarios at every configured distance.

    ``controller`` is a name of the registry (:mod:`ngmpc_jax.controllers`) and ``params`` its
    parameters. The linear ``unstable`` check (a Jury test of the DMPC loop) applies to the
    certifiable controllers on the linear plant only; elsewhere it is reported false and an
    unstable loop shows up as ``not_settled``, ``hunting`` or ``non_finite``.

    With ``progress``, a bar over the scenarios, then one line on stderr for each stage after it
    (the Jury test, the envelope's trajectories); ``log`` replaces those lines' printer.
    """
    import sys

    from tqdm.auto import tqdm

    say = log or ((lambda m: tqdm.write(f"montecarlo: {m}", file=sys.stderr)) if progress else (lambda m: None))

    t0 = time.perf_counter()
    scen = draw_scenarios(cfg, n, seed)
    pstatic = perturbation_static(cfg, scen)
    dist = step_distances(cfg)
    n_dist = dist.size
    metrics = {name: np.empty((n, n_dist)) for name in METRIC_NAMES}
    ctrl = controllers.get(controller)
    loop = LoopSpec.from_config(cfg, ctrl, dtype=cfg.montecarlo.dtype, smooth=False)
    with tqdm(total=n, desc="montecarlo", unit="scenario", disable=not progress, leave=False) as bar:
        for start, stop, first in chunks(n, cfg.montecarlo.chunk_size):
            res = _run_chunk(cfg, loop, params, scen.slice(first, stop), first, pstatic)
            for name in METRIC_NAMES:
                metrics[name][start:stop] = np.asarray(getattr(res.metrics, name), np.float64).reshape(
                    -1, n_dist)[start - first:]
            bar.update(stop - start)

    stable = np.ones(n, bool)
    if ctrl.certifiable and cfg.plant.kind != "physics":
        say(f"{n} scenarios run in {time.perf_counter() - t0:.1f} s; Jury test of the {n} perturbed linear loops")
        stable = perturbed_loop_stable(ctrl.design(params, loop.static, plant_from_config(cfg.plant), cfg.plant.Ts),
                                       *linear_plants(cfg, scen))
    per = failure_reasons({k: metrics[k] for k in METRIC_NAMES}, overshoot_limit_pct=cfg.montecarlo.overshoot_limit_pct,
                          u_limit=max(abs(cfg.mpc.u_min), abs(cfg.mpc.u_max)),
                          hunting_limit_mm=cfg.montecarlo.hunting_limit_mm)
    reasons = {k: v.any(axis=1) for k, v in per.items()}
    reasons["unstable"] = ~stable

    envelope = {}
    n_env = min(n, cfg.montecarlo.envelope_scenarios)
    if n_env and loop.profile:
        say("no envelope plot for a reference profile (montecarlo.envelope_scenarios is for steps of distances_mm)")
    elif n_env:
        say(f"trajectories of {n_env} scenarios for the envelope plot")
        res = _run_chunk(cfg, loop.replace(trajectories=True), params, scen.slice(0, n_env), 0, pstatic)
        ys = np.asarray(res.ys, np.float64).reshape(n_env, n_dist, -1)
        t = np.arange(ys.shape[-1]) * cfg.plant.Ts
        for j, r in enumerate(dist):
            p5, p50, p95 = np.percentile(ys[:, j], [5, 50, 95], axis=0)
            envelope[float(r)] = (t, p5, p50, p95)
    say(f"done in {time.perf_counter() - t0:.1f} s")
    return MonteCarloResult(scen, dist, metrics, reasons, envelope, time.perf_counter() - t0, len(jax.devices()),
                            cfg.steps, cfg.montecarlo.dtype, cfg.plant.kind, jax.process_count())


def shown(x: float, dtype: str) -> float:
    """``x`` as the summary shows it: a value computed in float32 to 6 significant digits, the precision
    float32 arithmetic leaves it (0.45, not 0.44999998807907104; 0.97, not 0.96999997, which is 97
    times 0.01 in float32); float64 values as they are."""
    x = float(x)
    return float(f"{x:.6g}") if dtype == "float32" and np.isfinite(x) else x


def _stats(x: np.ndarray, dtype: str = "float64") -> dict:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"p5": None, "p50": None, "p95": None, "mean": None, "max": None, "n": 0}
    p5, p50, p95 = np.percentile(x, [5, 50, 95])
    r = lambda v: shown(v, dtype)  # noqa: E731
    return {"p5": r(p5), "p50": r(p50), "p95": r(p95), "mean": r(np.mean(x)), "max": r(np.max(x)), "n": int(x.size)}


def summarise(res: MonteCarloResult, *, controller: str, config: str, package_version: str,
              gains: dict | None = None) -> dict:
    """The JSON summary (keys fixed by the Monte Carlo issue; timing and provenance apart)."""
    failed = np.any([res.reasons[k] for k in FAILURE_REASONS], axis=0)
    return {
        "n_scenarios": int(res.scenarios.n),
        "seed": int(res.scenarios.seed),
        "devices": int(res.devices),
        "processes": int(res.processes),
        "controller": controller,
        "gains": gains if gains is not None else {"file": config, "kind": "config", "sha256": None},
        "distances_mm": [float(x) for x in res.distances_mm],
        "failure_rate": float(np.mean(failed)) if res.scenarios.n else 0.0,
        "failures": {k: int(np.sum(res.reasons[k])) for k in FAILURE_REASONS},
        "metrics": {name: _stats(res.metrics[name], res.dtype) for name in METRIC_NAMES},
        "metrics_pooled_over": "every (scenario, distance) pair with a finite value; metrics_by_distance: per distance",
        "metrics_by_distance": {key: {name: _stats(res.metrics[name][:, j], res.dtype) for name in METRIC_NAMES}
                                for j, key in enumerate(distance_labels(res.distances_mm))},
        "timing": {"wall_s": res.wall_s,
                   "scenario_steps_per_s": res.scenarios.n * res.distances_mm.size * res.steps / max(res.wall_s, 1e-9)},
        "provenance": {"config": config, "package_version": package_version,
                       "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())},
    }


def scenarios_csv(res: MonteCarloResult) -> str:
    """One row per scenario: its perturbation values (the families that act on this plant kind), metrics
    per distance, and failure reasons."""
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    from ngmpc_jax.config import LINEAR_ONLY_FAMILIES, PHYSICS_ONLY_FAMILIES

    physics = res.plant_kind == "physics"
    idle = LINEAR_ONLY_FAMILIES if physics else PHYSICS_ONLY_FAMILIES   # families that do not act on this plant
    fams = [f for f in res.scenarios.values if f not in idle]
    pole = [] if physics else ["plant_max_pole"]
    cols = [f"{m}@{d}" for d in distance_labels(res.distances_mm) for m in METRIC_NAMES]
    w.writerow(["scenario"] + fams + pole + cols + ["failed"] + list(FAILURE_REASONS))
    failed = np.any([res.reasons[k] for k in FAILURE_REASONS], axis=0)
    num = lambda v: repr(shown(v, res.dtype))  # noqa: E731
    for i in range(res.scenarios.n):
        row = [i] + [repr(float(res.scenarios.values[f][i])) for f in fams]
        row += [] if physics else [repr(float(res.scenarios.plant_max_pole[i]))]
        row += [num(res.metrics[m][i, j]) for j in range(res.distances_mm.size) for m in METRIC_NAMES]
        row += [int(failed[i])] + [int(res.reasons[k][i]) for k in FAILURE_REASONS]
        w.writerow(row)
    return buf.getvalue()


def write_outputs(folder, res: MonteCarloResult, summary: dict, cfg: Config) -> None:
    """``summary.json``, ``scenarios.csv``, ``histograms.png``, ``envelope.png``, ``failures.png``."""
    from pathlib import Path

    from ngmpc_jax.io import write_json
    from ngmpc_jax.plotting import plot_envelope, plot_failures, plot_histograms

    folder = Path(folder)
    label = controllers.get(summary["controller"]).label
    n = res.scenarios.n
    write_json(folder / "summary.json", summary)
    (folder / "scenarios.csv").write_text(scenarios_csv(res))
    name = ", ".join(x for x in (Path(cfg.source).name, gains_label(summary.get("gains"))) if x)
    plot_histograms(folder / "histograms.png", res.metrics, METRIC_NAMES,
                    f"{label}, {n} perturbed plants at each distance ({name})", distances=res.distances_mm)
    if res.envelope:
        plot_envelope(folder / "envelope.png", res.envelope,
                      f"{label}: median and p5-p95 of {min(n, cfg.montecarlo.envelope_scenarios)} perturbed plants",
                      band=cfg.experiment.settling_band)
    plot_failures(folder / "failures.png", summary["failures"], n, f"failures by reason ({label}, {name})",
                  failed=int(round(summary["failure_rate"] * n)))


def summary_line(res: MonteCarloResult, summary: dict, out_dir: str) -> str:
    m = summary["metrics"]
    counts = ", ".join(f"{k} {summary['failures'][k]}" for k in FAILURE_REASONS)
    fmt = lambda d: "n/a" if d["p50"] is None else f"{d['p50']:.3f} (p95 {d['p95']:.3f})"  # noqa: E731
    on = f"{summary['devices']} device(s)" + (f" of {res.processes} processes" if res.processes > 1 else "")
    return (f"{res.scenarios.n} scenarios x {len(res.distances_mm)} distances on {on} in "
            f"{res.wall_s:.1f} s: failure rate {100 * summary['failure_rate']:.2f} % ({counts}); "
            f"settling {fmt(m['settling_time_s'])} s, overshoot {fmt(m['overshoot_pct'])} % (p50 and p95 pooled over "
            f"the distances; per distance in summary.json). Wrote {out_dir}/")
