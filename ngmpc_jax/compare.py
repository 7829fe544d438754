"""Measured closed-loop step responses against the simulation (``ngmpc compare``).

The measured log is the step-log CSV of :mod:`ngmpc_jax.logs` (``experiment, time_s, r_mm,
y_mm, u_pwm``; what ``ngmpc run-loop`` writes and what a rig's DAQ can log). Each experiment
is a step from rest at its first measured position ``y0`` (anywhere in the stroke) to a
constant reference ``r`` (above ``y0``: extending; below: retracting), sampled at the config's
``plant.Ts``; the same move is simulated from rest at ``y0`` (``experiment.start_mm``, a
bumpless start) with the same controller and gains (:func:`ngmpc_jax.experiment.simulate`,
the config's plant) over the experiment's length. Metrics are of the move in its own
direction (those of the closed-loop rollout). For
each experiment: the exact step metrics of both (:func:`ngmpc_jax.metrics.step_metrics_np`
on the measured samples; the simulation's own), side by side, and the trajectory error (RMS
and maximum of measured minus simulated position, RMS of the command difference).
"""

from __future__ import annotations

import math

import numpy as np

from .config import Config, replace
from .experiment import simulate
from .logs import LogError
from .metrics import METRIC_NAMES, move_metrics

__all__ = ["compare", "check_step", "write_outputs", "summary_line", "MIN_MOVE_MM"]

MIN_MOVE_MM = 0.5     # a step must move the reference at least this far from the start


def check_step(name: str, cols: dict, cfg: Config, source: str) -> tuple[float, float]:
    """``(r, y0)`` of a logged step (LogError, one line, for anything compare cannot take)."""
    t, r, y = cols["time_s"], cols["r_mm"], cols["y_mm"]
    if t.size * cfg.plant.Ts < 1.0:
        raise LogError(f"{source}: experiment {name}: {t.size} samples ({t.size * cfg.plant.Ts:g} s); compare needs "
                       "at least 1 s of a step")
    dt = np.diff(t)
    Ts = cfg.plant.Ts
    bad = np.nonzero(np.abs(dt - Ts) > 0.01 * Ts)[0]
    if bad.size:
        i = int(bad[0])
        raise LogError(f"{source}: experiment {name}: sample {i + 1} is {dt[i]:.6g} s after the one before, not "
                       f"plant.Ts = {Ts:g} s (within 1 %)")
    if np.ptp(r) != 0.0:
        i = int(np.nonzero(r != r[0])[0][0])
        raise LogError(f"{source}: experiment {name}: r_mm changes at sample {i} ({r[0]:g} -> {r[i]:g}); compare "
                       "takes steps to a constant reference")
    r0, y0 = float(r[0]), float(y[0])
    stroke = cfg.plant.stroke_mm
    if not 0.0 <= y0 <= stroke:
        raise LogError(f"{source}: experiment {name}: starts at y = {y0:g} mm, outside the stroke [0, {stroke:g}] mm")
    if not 0.0 <= r0 <= stroke:
        raise LogError(f"{source}: experiment {name}: r_mm {r0:g} outside [0, {stroke:g}] (the stroke)")
    if abs(r0 - y0) < MIN_MOVE_MM:
        raise LogError(f"{source}: experiment {name}: r_mm {r0:g} is within {MIN_MOVE_MM:g} mm of the start "
                       f"y = {y0:g} mm; compare takes steps (moves of at least {MIN_MOVE_MM:g} mm)")
    return r0, y0


def compare(cfg: Config, experiments: dict, *, controller: str = "ng-cmpc", params=None,
            source: str = "the log") -> dict:
    """``{"controller", "experiments": [{name, distance_mm, samples, measured, simulated,
    error, t, r, y, u, y_sim, u_sim}]}`` (module docstring)."""
    if not experiments:
        raise LogError(f"{source}: no experiments")
    band = cfg.experiment.settling_band
    out = []
    for name, cols in experiments.items():
        r, y0 = check_step(name, cols, cfg, source)
        n = int(cols["time_s"].size)
        dur = n * cfg.plant.Ts
        # the simulation starts at rest where the rod was measured first (bumpless, as the rig's controller)
        edits = {"experiment.duration_s": dur, "experiment.start_mm": y0 if y0 else 0.0,
                 "experiment.distances_mm": [r - y0]}
        run = replace(cfg, edits)
        sim = simulate(run, controller=controller, trajectories=True, params=params)["results"][0]
        y_sim, u_sim = np.asarray(sim["y_mm"], np.float64), np.asarray(sim["u_pwm"], np.float64)
        y, u = cols["y_mm"], cols["u_pwm"]
        meas = move_metrics(y, u, r, y0, cfg.plant.Ts, band)
        dy = y - y_sim
        out.append({"experiment": name, "distance_mm": r - y0, "start_mm": y0, "reference_mm": r, "samples": n,
                    "measured": {k: _num(meas[k]) for k in METRIC_NAMES},
                    "simulated": {k: sim[k] for k in METRIC_NAMES},
                    "error": {"y_rms_mm": float(np.sqrt(np.mean(dy * dy))), "y_max_abs_mm": float(np.max(np.abs(dy))),
                              "u_rms_pwm": float(np.sqrt(np.mean((u - u_sim) ** 2)))},
                    "t": cols["time_s"], "r": cols["r_mm"], "y": y, "u": u, "y_sim": y_sim, "u_sim": u_sim})
    return {"controller": controller, "experiments": out}


def _num(v):
    v = float(v)
    return v if math.isfinite(v) else None


def _fmt(v) -> str:
    return "" if v is None else repr(float(v))


def write_outputs(folder, res: dict, cfg: Config, measured_path: str) -> None:
    """``compare.csv`` (one row per experiment and metric), ``compare.json``, ``compare_<name>.png``."""
    from pathlib import Path

    from .io import write_json
    from .plotting import plot_compare

    folder = Path(folder)
    rows = ["experiment,distance_mm,metric,measured,simulated,difference"]
    for e in res["experiments"]:
        for k in METRIC_NAMES:
            m, s = e["measured"][k], e["simulated"][k]
            d = None if m is None or s is None else m - s
            rows.append(f"{e['experiment']},{e['distance_mm']!r},{k},{_fmt(m)},{_fmt(s)},{_fmt(d)}")
        for k, v in e["error"].items():
            rows.append(f"{e['experiment']},{e['distance_mm']!r},trajectory_{k},,,{v!r}")
    (folder / "compare.csv").write_text("\n".join(rows) + "\n")
    keep = ("experiment", "distance_mm", "samples", "measured", "simulated", "error")
    write_json(folder / "compare.json", {"config": cfg.source, "measured": str(measured_path),
                                         "controller": res["controller"],
                                         "experiments": [{k: e[k] for k in keep} for e in res["experiments"]]})
    for e in res["experiments"]:
        plot_compare(folder / f"compare_{_file_part(e['experiment'])}.png", e["t"], e["r"], e["y"], e["u"], e["y_sim"],
                     e["u_sim"], f"{e['experiment']}: {e['distance_mm']:g} mm step, measured and simulated "
                     f"({res['controller']}); RMS error {e['error']['y_rms_mm']:.3g} mm")


def _file_part(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)[:80]


def summary_line(res: dict, out_dir: str) -> str:
    worst = max(res["experiments"], key=lambda e: e["error"]["y_rms_mm"])
    return (f"compared {len(res['experiments'])} measured experiment(s) with the simulation ({res['controller']}): "
            f"worst RMS position error {worst['error']['y_rms_mm']:.3g} mm ({worst['experiment']}); wrote "
            f"{out_dir}/compare.csv, compare.json, compare_<experiment>.png")
