"""A calibrated plant: the identified model plus fixed perturbation values fitted so that
simulated CMPC matches the paper's measured CMPC column (rise and settling times).

The fit uses the perturbation families of :mod:`ngmpc_jax.perturbations` and the batched
rollout: ``n`` random plants inside :data:`BOUNDS`, then ``rounds`` rounds of Gaussian
refinement around the 50 best (shrinking by 0.6 per round). The score is the worst relative
error over ``t_r`` and ``t_s`` at the paper's three distances; the target is 10 %.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from ngmpc_jax.closed_loop import rollout
from ngmpc_jax.config import Config, nominal
from ngmpc_jax.loop import LoopSpec
from ngmpc_jax.model import plant_from_config
from ngmpc_jax.paper import paper_table2
from ngmpc_jax.perturbations import Perturbation, PerturbationStatic

__all__ = ["FAMILIES", "BOUNDS", "Calibration", "calibrate", "perturbation_of"]

FAMILIES = ("gain", "gain_retract", "deadzone_extend", "deadzone_retract", "delay", "coulomb", "stiction")
BOUNDS = {"gain": (0.1, 1.5), "gain_retract": (0.3, 1.5), "deadzone_extend": (0.0, 150.0),
          "deadzone_retract": (0.0, 150.0), "delay": (0.0, 10.0), "coulomb": (0.0, 80.0), "stiction": (0.0, 120.0)}
MAX_DELAY = 10


@dataclasses.dataclass
class Calibration:
    values: dict          # family -> value (delay in whole samples)
    error: float          # worst relative error over t_r and t_s
    distances: list
    t_r: list             # simulated CMPC on the calibrated plant
    t_s: list
    paper_t_r: list
    paper_t_s: list
    evaluated: int


def perturbation_of(values: dict, B: int, stroke_mm: float) -> tuple[Perturbation, PerturbationStatic]:
    """The :class:`Perturbation` of family values (scalars, or ``(B,)`` arrays; absent: nominal) for
    ``B`` scenarios, no noise, no quantisers, end stops at 0 and ``stroke_mm`` (``plant.stroke_mm``)."""
    f = lambda name: jnp.broadcast_to(jnp.asarray(values.get(name, nominal(name)), jnp.float64), (B,))  # noqa: E731
    delay = jnp.broadcast_to(jnp.asarray(np.round(values.get("delay", nominal("delay"))), jnp.int32), (B,))
    pert = Perturbation(f("gain"), f("gain_extend"), f("gain_retract"), f("deadzone_extend"),
                        f("deadzone_retract"), delay, f("stiction"), f("coulomb"), jnp.zeros(B),
                        jnp.zeros(B), jnp.zeros((B, 2), jnp.uint32))
    ps = PerturbationStatic(max_delay=MAX_DELAY, deadzone=True, gain=True, friction=True, end_stops=True,
                            stroke_mm=stroke_mm, companion=True)
    return pert, ps


def _score(cfg: Config, X: np.ndarray, dist: np.ndarray, tr_ref, ts_ref, steps: int):
    n, nd = X.shape[0], dist.size
    pert, ps = perturbation_of({name: np.repeat(X[:, i], nd) for i, name in enumerate(FAMILIES)}, n * nd,
                               cfg.plant.stroke_mm)
    loop = LoopSpec.from_config(cfg, "cmpc", steps=steps, dtype="float32", smooth=False)
    res = rollout(loop, loop.controller.params(cfg), np.tile(dist, n), plant_from_config(cfg.plant),
                  perturbation=pert, perturbation_static=ps)
    tr = np.asarray(res.metrics.rise_time_s, np.float64).reshape(n, nd)
    ts = np.asarray(res.metrics.settling_time_s, np.float64).reshape(n, nd)
    err = np.maximum(np.abs(tr / tr_ref - 1).max(1), np.abs(ts / ts_ref - 1).max(1))
    return np.where(np.isfinite(err), err, np.inf), tr, ts


def calibrate(cfg: Config, *, n: int = 20000, rounds: int = 6, seed: int = 0, duration_s: float = 5.0,
              log=None) -> Calibration:
    """Fit the families of :data:`FAMILIES` to the paper's CMPC rise and settling times. ``log`` gets a
    line per round (the best worst relative error so far)."""
    say = log or (lambda msg: None)
    paper = paper_table2()
    dist = np.asarray([d for d in cfg.experiment.distances_mm if (float(d), "CMPC") in paper], np.float64)
    tr_ref = np.array([paper[(float(d), "CMPC")]["t_r_s"] for d in dist])
    ts_ref = np.array([paper[(float(d), "CMPC")]["t_s_s"] for d in dist])
    steps = int(round(duration_s / cfg.plant.Ts))
    lo = np.array([BOUNDS[f][0] for f in FAMILIES])
    hi = np.array([BOUNDS[f][1] for f in FAMILIES])
    rng = np.random.default_rng(np.random.SeedSequence([seed, 13]))
    X = lo + (hi - lo) * rng.uniform(size=(n, len(FAMILIES)))
    e, _, _ = _score(cfg, X, dist, tr_ref, ts_ref, steps)
    say(f"calibration: {n} random candidates, best worst relative error {100 * float(np.min(e)):.1f} %")
    for k in range(rounds):
        best = X[np.argsort(e)[:50]]
        Y = np.clip(np.repeat(best, n // 100, axis=0)
                    + rng.normal(size=(50 * (n // 100), len(FAMILIES))) * (hi - lo) * 0.15 * 0.6**k, lo, hi)
        ey, _, _ = _score(cfg, Y, dist, tr_ref, ts_ref, steps)
        X, e = np.concatenate([X, Y]), np.concatenate([e, ey])
        say(f"calibration: round {k + 1} of {rounds}, best worst relative error {100 * float(np.min(e)):.1f} %")
    i = int(np.argmin(e))
    x = X[i].copy()
    x[FAMILIES.index("delay")] = round(x[FAMILIES.index("delay")])
    e1, tr, ts = _score(cfg, x[None], dist, tr_ref, ts_ref, steps)
    values = {f: float(v) for f, v in zip(FAMILIES, x)}
    values["delay"] = int(values["delay"])
    return Calibration(values, float(e1[0]), dist.tolist(), tr[0].tolist(), ts[0].tolist(), tr_ref.tolist(),
                       ts_ref.tolist(), int(X.shape[0]))
