"""Grid and random search of the tuned parameters, scored like the gradient tuner, and the Pareto front.

Every point is run on the tuner's scenario batch (:mod:`tuning.batch`: the nominal
plant and ``tuning.n_plants`` perturbed ones at every distance) and scored with

* the same objective as the gradient tuner (:class:`tuning.problem.TuningProblem`), so
  the best grid point and the tuned gains are compared on one number;
* the exact metrics over the batch: settling time (a scenario that never settles counts
  as the whole experiment), overshoot, and the robust failure rate, the fraction of
  perturbed plants that fail at some distance, by the Monte Carlo's definition
  (:func:`ngmpc_jax.metrics.failure_reasons`: not settled, non-finite, overshoot above
  ``montecarlo.overshoot_limit_pct``, ``|u|`` above the limit, hunting).

Points are evaluated in chunks of ``tuning.grid.chunk_size`` (``vmap`` over points, the
scenarios inside), one compiled program for all chunks. In a multi-process run (``ngmpc grid
--distributed``) process ``i`` of ``n`` evaluates chunks ``i, i + n, i + 2n, ...`` on its own
devices and the chunks' scores are all-gathered; every chunk is the same computation as in one
process, so ``grid.csv`` is the same file (a grid of fewer than ``n`` chunks leaves processes idle). The Pareto front is the set of
points that no other point beats on all of (p95 settling time, p95 overshoot, failure
rate) while being strictly better on one.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import io
import itertools
import time

import jax
import jax.numpy as jnp
import numpy as np

from ngmpc_jax.config import Config, ConfigError
from ngmpc_jax.design import Params
from ngmpc_jax.distributed import allgather, process_info
from ngmpc_jax.metrics import failure_reasons

from .problem import TuningProblem, make_problem

__all__ = ["GridResult", "grid_points", "grid_search", "pareto_front", "grid_csv", "pareto_csv", "summary_line",
           "write_outputs", "best_config", "dominated_by", "CRITERIA_LABELS"]

CRITERIA = ("settling_p95_s", "overshoot_p95_pct", "failure_rate")
SCORES = ("objective", "performance", "noise", "penalty", "spectral_radius", "certified", "settling_nominal_s",
          "overshoot_nominal_pct", "settling_p50_s", "settling_p95_s", "overshoot_p95_pct", "overshoot_max_pct",
          "failure_rate")


@dataclasses.dataclass
class GridResult:
    axes: list                 # axis names
    columns: dict              # name -> (P,) values (axes, objective terms, metrics)
    front: np.ndarray          # (P,) bool
    criteria: tuple
    n_points: int
    n_scenarios: int
    wall_s: float
    mode: str


def grid_points(cfg: Config) -> dict:
    """Axis name -> (P,) values: the Cartesian product, or random (log-)uniform samples."""
    g = cfg.tuning.grid
    if g.mode == "grid":
        mesh = list(itertools.product(*[a.points() for a in g.axes]))
        arr = np.asarray(mesh, np.float64).reshape(-1, len(g.axes))
        return {a.name: arr[:, i] for i, a in enumerate(g.axes)}
    rng = np.random.default_rng(np.random.SeedSequence([g.seed, 11]))
    out = {}
    for a in g.axes:
        u = rng.uniform(size=g.samples)
        out[a.name] = (np.exp(np.log(a.low) + u * (np.log(a.high) - np.log(a.low))) if a.scale == "log"
                       else a.low + u * (a.high - a.low))
    return out


_RULES = {"k": (lambda x: x >= 0, ">= 0"), "e_max": (lambda x: x > 0, "> 0 mm"), "R": (lambda x: x > 0, "> 0"),
          "alpha": (lambda x: (x >= 0) & (x < 1), "in [0, 1)")}


def _params(prob: TuningProblem, pts: dict) -> Params:
    """Batched Params (leading axis P) with the axis values in place of the start's."""
    P = next(iter(pts.values())).size
    base = prob.base
    out = {name: np.broadcast_to(np.asarray(getattr(base, name), np.float64), (P,) + np.shape(getattr(base, name))).copy()
           for name in Params._fields}
    for name, v in pts.items():
        if name == "poles":
            p0 = np.asarray(base.poles, np.float64)
            poles = v[:, None] + (p0 - p0[0])[None, :]
            if np.any(np.abs(poles) >= 1):
                raise ConfigError("tuning.grid.poles puts an observer pole outside the unit disk "
                                  f"(the other poles keep their spacing from observer.poles {p0.tolist()})")
            out["poles"] = poles
        else:
            ok, rule = _RULES[name]
            bad = ~ok(v)
            if np.any(bad):
                raise ConfigError(f"tuning.grid.{name} must be {rule}, got {float(v[bad][0]):g}")
            out[name] = v
    if np.any(np.asarray(out["k"]) * np.asarray(out["e_max"]) > 50):
        raise ConfigError("tuning.grid: k * e_max must stay <= 50 so cosh(k e_max) stays finite")
    return Params(**{k: jnp.asarray(v) for k, v in out.items()})


def _evaluator(prob: TuningProblem):
    cfg = prob.cfg
    T = prob.steps * cfg.plant.Ts
    nd = prob.batch.n_distances
    limits = dict(overshoot_limit_pct=cfg.montecarlo.overshoot_limit_pct,
                  u_limit=max(abs(cfg.mpc.u_min), abs(cfg.mpc.u_max)),
                  hunting_limit_mm=cfg.montecarlo.hunting_limit_mm)

    def one(p, data):
        loss, terms, res = prob.evaluate(p, data)
        m = res.metrics
        ts = jnp.where(jnp.isnan(m.settling_time_s), T, m.settling_time_s)
        os = m.overshoot_pct
        # the Monte Carlo's definition (ngmpc_jax.metrics.failure_reasons), without its Jury test
        fail = functools.reduce(jnp.logical_or, failure_reasons(m, **limits, xp=jnp).values())
        fail_plant = jnp.any(fail.reshape(-1, nd)[1:], axis=1)   # perturbed plants only (row 0 is nominal)
        return {
            "objective": loss, "performance": terms.performance, "noise": terms.noise, "penalty": terms.penalty,
            "spectral_radius": terms.rho, "certified": prob.certified(terms).astype(jnp.float64),
            "settling_nominal_s": jnp.mean(ts[:nd]), "overshoot_nominal_pct": jnp.max(os[:nd]),
            "settling_p50_s": jnp.quantile(ts, 0.5), "settling_p95_s": jnp.quantile(ts, 0.95),
            "overshoot_p95_pct": jnp.quantile(os, 0.95), "overshoot_max_pct": jnp.max(os),
            "failure_rate": jnp.mean(fail_plant) if prob.batch.n_plants else jnp.asarray(0.0),
        }

    return jax.jit(jax.vmap(one, in_axes=(0, None)))


def pareto_front(X: np.ndarray) -> np.ndarray:
    """Non-dominated rows of ``X (P, c)`` (all criteria minimised; non-finite rows never on the front)."""
    X = np.asarray(X, np.float64)
    ok = np.all(np.isfinite(X), axis=1)
    front = ok.copy()
    idx = np.nonzero(ok)[0]
    Y = X[idx]
    for j, i in enumerate(idx):
        dominated = np.all(Y <= Y[j], axis=1) & np.any(Y < Y[j], axis=1)
        if np.any(dominated):
            front[i] = False
    return front


def grid_search(cfg: Config, *, progress: bool = True, n_plants: int | None = None,
                steps: int | None = None) -> GridResult:
    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    prob = make_problem(cfg, n_plants=n_plants, steps=steps, smooth=False)   # no gradient: the exact rules
    pts = grid_points(cfg)
    params = _params(prob, pts)
    P = next(iter(pts.values())).size
    chunk = min(cfg.tuning.grid.chunk_size, P)
    run = _evaluator(prob)
    data = prob.data()
    n_chunks = -(-P // chunk)
    me, n_proc = process_info()
    mine = list(range(me, n_chunks, n_proc))          # this process's chunks (all of them in one process)
    per = -(-n_chunks // n_proc)                      # chunks per process, the last ones padded
    scores = np.full((per, len(SCORES), chunk), np.nan)
    with tqdm(total=len(mine) * chunk, desc="grid", unit="point", disable=not progress, leave=False) as bar:
        for j, c in enumerate(mine):
            idx = np.minimum(np.arange(c * chunk, (c + 1) * chunk), P - 1)   # pad the last chunk: one compile
            out = run(jax.tree.map(lambda x: x[idx], params), data)
            scores[j] = np.stack([np.asarray(out[k], np.float64) for k in SCORES])
            bar.update(chunk)
    every = allgather(scores)                         # (processes, per, scores, chunk); chunk c at [c % n, c // n]
    flat = np.concatenate([every[c % n_proc, c // n_proc] for c in range(n_chunks)], axis=1)[:, :P]
    columns = {name: np.asarray(v) for name, v in pts.items()}
    columns.update({k: flat[i] for i, k in enumerate(SCORES)})
    front = pareto_front(np.stack([columns[c] for c in CRITERIA], axis=1))
    return GridResult(list(pts), columns, front, CRITERIA, P, prob.batch.size, time.perf_counter() - t0,
                      cfg.tuning.grid.mode)


def _csv(res: GridResult, rows) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    names = list(res.columns)
    w.writerow(names + ["pareto"])
    for i in rows:
        w.writerow([repr(float(res.columns[n][i])) for n in names] + [int(res.front[i])])
    return buf.getvalue()


def grid_csv(res: GridResult) -> str:
    return _csv(res, range(res.n_points))


def pareto_csv(res: GridResult) -> str:
    """The front, sorted by p95 settling time."""
    idx = np.nonzero(res.front)[0]
    return _csv(res, idx[np.argsort(res.columns["settling_p95_s"][idx], kind="stable")])


def best_index(res: GridResult) -> int:
    obj = np.where(np.isfinite(res.columns["objective"]), res.columns["objective"], np.inf)
    return int(np.argmin(obj))


CRITERIA_LABELS = {"settling_p95_s": "settling time, p95 over the batch [s]",
                   "overshoot_p95_pct": "overshoot, p95 over the batch [%]",
                   "failure_rate": "failure rate (fraction of perturbed plants)"}


def _at(res: GridResult, i: int) -> str:
    return ", ".join(f"{a} = {res.columns[a][i]:.4g}" for a in res.axes)


def dominated_by(res: GridResult, i: int) -> int | None:
    """A front point that dominates point ``i`` on the criteria (the one of least objective), or None."""
    X = np.stack([res.columns[c] for c in res.criteria], axis=1)
    dom = np.all(X <= X[i], axis=1) & np.any(X < X[i], axis=1) & res.front
    if not dom.any():
        return None
    idx = np.nonzero(dom)[0]
    return int(idx[np.argmin(res.columns["objective"][idx])])


def summary_line(res: GridResult, out_dir: str) -> str:
    i = best_index(res)
    c = res.columns
    j = dominated_by(res, i)
    where = ("on the Pareto front" if res.front[i] else
             "not on the Pareto front: the objective is the tuner's (its performance, noise and stability terms), "
             "not these criteria, and "
             + ("nothing" if j is None else f"{_at(res, j)}") + " beats it on all three criteria")
    return (f"{res.n_points} {'grid' if res.mode == 'grid' else 'random'} points x {res.n_scenarios} scenarios in "
            f"{res.wall_s:.1f} s: best objective {c['objective'][i]:.4g} at {_at(res, i)} (settling p95 "
            f"{c['settling_p95_s'][i]:.3f} s, overshoot p95 {c['overshoot_p95_pct'][i]:.2f} %, failure rate "
            f"{100 * c['failure_rate'][i]:.1f} %; {where}; written as best.toml); {int(res.front.sum())} points on "
            f"the Pareto front of {', '.join(res.criteria)} (pareto.csv, pareto.png). Wrote {out_dir}/")


def best_config(res: GridResult, cfg: Config) -> Config:
    """``cfg`` with the grid point of least objective."""
    from .tune import with_params

    i = best_index(res)
    p = {"k": cfg.nonlinear_gain.k, "e_max": cfg.nonlinear_gain.e_max, "R": cfg.mpc.R, "alpha": cfg.mpc.alpha,
         "poles": np.asarray(cfg.observer.poles, np.float64)}
    for a in res.axes:
        v = float(res.columns[a][i])
        p[a] = p["poles"] - p["poles"][0] + v if a == "poles" else v
    return with_params(cfg, Params(**{k: np.asarray(v, np.float64) for k, v in p.items()}))


def write_outputs(folder, res: GridResult, cfg: Config) -> None:
    """``grid.csv``, ``pareto.csv``, ``pareto.png`` and ``best.toml`` of ``ngmpc grid``."""
    from pathlib import Path

    from ngmpc_jax.config import config_like_source
    from ngmpc_jax.plotting import plot_pareto

    folder = Path(folder)
    (folder / "grid.csv").write_text(grid_csv(res))
    (folder / "pareto.csv").write_text(pareto_csv(res))
    i = best_index(res)
    plot_pareto(folder / "pareto.png", res.columns, res.front, res.criteria,
                f"{res.n_points} points x {res.n_scenarios} scenarios ({Path(cfg.source).name})",
                best=i, axis_labels=[CRITERIA_LABELS.get(c, c) for c in res.criteria])
    c = res.columns
    head = (f"# Best objective of `ngmpc grid {cfg.source}`: {c['objective'][i]:.6g} at {_at(res, i)} over "
            f"{res.n_points} points x {res.n_scenarios} scenarios\n# (settling p95 {c['settling_p95_s'][i]:.3f} s, "
            f"overshoot p95 {c['overshoot_p95_pct'][i]:.2f} %, failure rate {100 * c['failure_rate'][i]:.1f} %; "
            f"{'on' if res.front[i] else 'not on'} the Pareto front of pareto.csv).")
    (folder / "best.toml").write_text(config_like_source(best_config(res, cfg), head))
