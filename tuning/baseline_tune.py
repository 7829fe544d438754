"""Tuning the baselines (PI, PFC-O) with the same tuner and objective as NG-CMPC.

The scenario batch (:mod:`tuning.batch`), the per-scenario loss and its aggregation
(:mod:`tuning.objective`) and the optimiser (:mod:`tuning.tuner`: clipped Adam, vmapped
restarts, plateau stop) are those of ``ngmpc tune``; only the controller differs. PI tunes
``kp`` and ``ki``, PFC-O its closed-loop response time ``clrt_s`` (log-scaled into the bounds
each controller's module declares: :meth:`~ngmpc_jax.controllers.base.Controller.tunable`). There is no linear certification for them (the spectral-radius and ``k_nl``
margins are NG-CMPC's), so the objective has no stability penalty and every iterate counts;
an unstable candidate shows up as a large objective (it never settles).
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
from ngmpc_jax.loop import LoopSpec

from .batch import make_batch
from .objective import aggregate, scenario_loss
from .params import log_squash, log_unsquash
from .tune import optimiser_settings
from .tuner import optimise, restart_starts

__all__ = ["BaselineOutcome", "tune_baseline", "write_outputs", "summary_line"]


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
    """Tune the registry's controller ``kind`` (its :meth:`tunable` parameters, log-scaled)."""
    t0 = time.perf_counter()
    ctrl = controllers.get(kind)
    bounds = {k: b for k, (_, b) in ctrl.tunable(cfg).items()}
    t = cfg.tuning
    batch = make_batch(cfg, t.n_plants, t.seed, friction="lugre")   # a gradient tuner: never exact stick/slip
    data = batch.data()
    base = ctrl.params(cfg)
    loop = LoopSpec.from_config(cfg, ctrl, dtype=t.dtype)
    start = {k: float(getattr(base, k)) for k in bounds}

    def params(theta):
        v = _to_phys(theta, bounds)
        return base._replace(**v)

    def loss(theta, d):
        res = rollout(loop, params(theta), d["distances_mm"], d["plant"], d["design_plant"],
                      perturbation=d["perturbation"], perturbation_static=batch.pstatic)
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
    return BaselineOutcome(kind, start, tuned, l0, res.loss, hist, names, ctrl.with_params(cfg, base._replace(**tuned)),
                           time.perf_counter() - t0, res.steps_run)


def write_outputs(folder, o: BaselineOutcome, cfg: Config, version: str) -> None:
    """``tuned.toml``, ``history.csv``, ``loss.png`` and ``report.md`` of ``ngmpc tune --controller KIND``."""
    import csv
    import io
    from pathlib import Path

    import tomli_w

    from ngmpc_jax.config import config_to_dict
    from ngmpc_jax.plotting import plot_loss

    folder = Path(folder)
    label = controllers.get(o.kind).label
    head = (f"# {label} tuned by ngmpc-jax {version} from {cfg.source}: objective "
            f"{o.loss_start:.6g} -> {o.loss_tuned:.6g} ({_same(cfg)}).\n\n")
    (folder / "tuned.toml").write_text(head + tomli_w.dumps(config_to_dict(o.tuned_config)))
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["step", "loss", *o.names])
    w.writerows([[h[0], *map(repr, h[1:])] for h in o.history])
    (folder / "history.csv").write_text(buf.getvalue())
    plot_loss(folder / "loss.png", np.array([[h[1]] for h in o.history]), 0,
              f"{label} tuning objective ({Path(cfg.source).name})")
    L = [f"# {label} tuning: {cfg.source}", "",
         f"{_same(cfg, md=True)}; no linear certification exists for this controller, so there is no stability "
         "penalty.", "",
         "| parameter | start | tuned |", "|---|---|---|"]
    L += [f"| {k} | {o.start[k]:.5g} | {o.tuned[k]:.5g} |" for k in o.names]
    L += ["", f"Objective: {o.loss_start:.6g} -> {o.loss_tuned:.6g} in {o.steps_run} steps ({o.wall_s:.1f} s).", ""]
    (folder / "report.md").write_text("\n".join(L))


def summary_line(o: BaselineOutcome, out_dir: str) -> str:
    label = controllers.get(o.kind).label
    return (f"Tuned {label} ({', '.join(f'{k} {o.start[k]:.4g} -> {o.tuned[k]:.4g}' for k in o.names)}) "
            f"in {o.steps_run} steps ({o.wall_s:.0f} s): objective {o.loss_start:.4g} -> {o.loss_tuned:.4g}, "
            f"{_same(o.tuned_config)}. Wrote {out_dir}/")


def _same(cfg, md: bool = False) -> str:
    """What the baseline shares with ``ngmpc tune`` for NG-CMPC: one search, on the batch of ``tuning.seed``."""
    tick = "`" if md else ""
    if cfg.tuning.batches == 1:
        return ("Same scenario batch, per-scenario loss, aggregation and optimiser as " + tick + "ngmpc tune" + tick
                + " for NG-CMPC") if md else "same batch, objective and optimiser as NG-CMPC"
    return (f"one search on the batch of tuning.seed = {cfg.tuning.seed} (NG-CMPC's tuning.batches = "
            f"{cfg.tuning.batches} searches do not apply to this controller), with NG-CMPC's objective and optimiser")
