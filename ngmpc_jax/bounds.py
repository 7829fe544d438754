"""What no controller can beat: a lower bound on the settling time from the plant and the command limits alone.

A step's settling time (:mod:`ngmpc_jax.metrics`) is the time of the first sample after the last
one outside ``r +- band r``, so it is at least the time of the first sample inside the band. Here
each scenario's plant runs from rest under the full command, ``u_max`` for an extending move and
``u_min`` for a retracting one, held from ``k = 0``, through the closed loop's own plant path
(:mod:`ngmpc_jax.plants`: transport delay, PWM quantisation, every perturbation family). The first
sample at which the rod is at or past the band's near edge is its *full-command arrival* (a
controller's rod must get that far before it can be inside the band at all).

On a plant whose rod gets farther the harder it is pushed, no command within the limits gets it
there sooner, so the arrival bounds every controller's settling time from below (the unconstrained
``mpc`` of the registry has no limits and is not bounded by it). On the linear model that holds
exactly when its impulse response is nonnegative (eq. (1): three positive real poles and a positive
gain, so the response is a convolution of positive geometric sequences; checked here over the
experiment, scenario by scenario) and its command path is monotone (quantiser, delay, dead zone and
gain are), and only without end stops, stiction and Coulomb loss: at an end stop or while stuck
the linear model zeroes the rod's motion but keeps the last drive, so pushing into the stop with
``u_min`` and then switching to ``u_max`` kicks like a step of twice the drive and arrives sooner
(30-45 % sooner on ``configs/paper.toml``'s rigs, ``tests/test_bounds.py``). Those cases are
refused. On the physics plant it is the physical argument (more supply flow into the driving
chamber and more exhaust from the other push harder), which ``tests/test_bounds.py`` checks:
every controller's closed loop, a bang-bang one included (it meets the bound sample for sample), on
exact stick/slip rigs, extending and retracting; and on the linear model, the bound against a
plain NumPy loop. A settling target below the bound's p95 is out of reach, counting a move that
never settles as over the target (the Monte Carlo leaves those out of its percentiles and fails
them as ``not_settled`` instead). The Monte Carlo's float32 metrics can put a settling time a
sample below the float64 bound, rarely.
"""

from __future__ import annotations

from . import _x64  # noqa: F401  (float64 on)

import math

import jax
import jax.numpy as jnp
import numpy as np

from . import plants
from .loop import experiment_moves
from .model import plant_from_config
from .scenarios import (ScenarioSet, chunks, distance_labels, draw_scenarios, perturbation_arrays, perturbation_static,
                        simulated_plant)

__all__ = ["full_command_arrival", "arrival_summary"]

_NEVER = 1e300   # "never reached" inside the percentiles (inf would interpolate to nan)


def _arrival(plant, pert, pstatic, start, r, u, band, steps: int):
    """First sample index ``k`` with the rod at or past the near edge of ``r +- band |r - start|``
    under the constant command ``u`` from rest at ``start``; ``steps`` if it never gets there. (At
    or past, not inside: at full speed the rod can cross a narrow band between two samples.)"""
    pl = plants.prepare(plant)
    d = jnp.abs(r - start)
    sgn = jnp.where(r >= start, 1.0, -1.0)

    def body(c, k):
        xp, first = c
        reached = sgn * (plants.output(pl, xp) - r) >= -band * d
        first = jnp.where((first == steps) & reached, k, first)
        return (plants.step(pl, pert, pstatic, xp, u), first), None

    init = (plants.init(pl, pstatic, start), jnp.asarray(steps, jnp.int32))
    (_, first), _ = jax.lax.scan(body, init, jnp.arange(steps, dtype=jnp.int32))
    return first


def _linear_refusal(cfg, scen: ScenarioSet, steps: int) -> str | None:
    """Why the full command is not the fastest on this linear model (``None``: it is)."""
    if cfg.perturbations.end_stops:
        return "perturbations.end_stops = true"
    for name in ("stiction", "coulomb"):
        if np.any(scen.values[name] != 0.0):
            return f"perturbations.{name} is not 0"
    Ap, Bp, Cp = (np.asarray(x, np.float64) for x in (cfg.plant.Ap, cfg.plant.Bp, cfg.plant.Cp))
    Ap = scen.Ap if scen.Ap is not None else Ap[None]
    Bp = (scen.Bp if scen.Bp is not None else Bp.reshape(1, -1, 1)).reshape(Ap.shape[0], -1)
    Cp = (scen.Cp if scen.Cp is not None else Cp.reshape(1, 1, -1)).reshape(Ap.shape[0], -1)
    x, low, peak = Bp, np.zeros(len(Ap)), np.zeros(len(Ap))
    for _ in range(steps):   # the impulse response Cp Ap^j Bp of every scenario's model
        h = np.einsum("si,si->s", Cp, x)
        low, peak = np.minimum(low, h), np.maximum(peak, np.abs(h))
        x = np.einsum("sij,sj->si", Ap, x)
    if np.any(low < -1e-9 * np.maximum(peak, 1e-300)):   # negative beyond round-off, relative to each model's peak
        return "plant.Ap, plant.Bp, plant.Cp: the impulse response goes negative (a model that can ring)"
    return None


def full_command_arrival(cfg, scen: ScenarioSet | None = None, *, n: int | None = None, seed: int = 0) -> np.ndarray:
    """Full-command arrival times (s), ``(n, D)`` for the ``D`` moves of ``experiment.distances_mm``.

    ``scen`` or ``n`` (``draw_scenarios(cfg, n, seed)``, the Monte Carlo's rigs for that seed) gives
    the plants, run in chunks of ``montecarlo.chunk_size`` as the Monte Carlo runs them. ``inf``
    where the rod never reaches the band within ``experiment.duration_s``. ``ConfigError`` for a
    reference profile (after its first step the plant is not at rest) and for a linear model on
    which the full command is not the fastest (module docstring).
    """
    from .config import ConfigError

    if (scen is None) == (n is None):
        raise ValueError("give scen or n, not both")
    if cfg.experiment.profile:
        raise ConfigError("experiment.profile: the full-command bound is for steps from rest (experiment.distances_mm)")
    if scen is None:
        scen = draw_scenarios(cfg, n, seed)
    steps = int(cfg.steps)
    if cfg.plant.kind != "physics":
        why = _linear_refusal(cfg, scen, steps)
        if why is not None:
            raise ConfigError(f"{why}: on this linear model the full command is not the fastest, so its arrival "
                              "bounds no settling time (ngmpc_jax.bounds; the physics plant has no such limit)")
    refs, start = experiment_moves(cfg)
    D = refs.size
    if start is None:   # as the rollout: the physics plant's own initial position, else 0
        start = float(cfg.physics_plant.initial_position_mm) if cfg.plant.kind == "physics" else 0.0
    band = float(cfg.experiment.settling_band)
    pstatic = perturbation_static(cfg, scen)
    design = plant_from_config(cfg.plant)
    out = np.empty((scen.n, D))
    run = None
    for lo, hi, first in chunks(scen.n, cfg.montecarlo.chunk_size):
        part = scen.slice(first, hi)
        B = part.n * D
        plant, _ = plants.canonical(simulated_plant(cfg, part, D), design, B)
        pert = jax.tree.map(lambda x: jnp.repeat(x, D, axis=0), perturbation_arrays(part, first))
        r = jnp.asarray(np.tile(refs, part.n), jnp.float64)
        u = jnp.where(r >= start, float(cfg.mpc.u_max), float(cfg.mpc.u_min))
        if run is None:   # one program for every chunk (they are all the same size)
            run = jax.jit(jax.vmap(lambda p, q, ri, ui: _arrival(p, q, pstatic, start, ri, ui, band, steps),
                                   in_axes=(plants.batch_axis(plant), 0, 0, 0)))
        out[lo:hi] = np.asarray(run(plant, pert, r, u)).reshape(part.n, D)[lo - first:]
    return np.where(out >= steps, math.inf, out * float(cfg.plant.Ts))


def arrival_summary(t: np.ndarray, distances, target_s: float | None = None) -> dict:
    """Percentiles of the arrival times ``t (n, D)`` per distance and pooled (the Monte Carlo's
    pooling of settling times), and the share of (rig, distance) pairs slower than ``target_s``:
    the least share of them on which any controller misses that settling target."""
    def stats(x):
        big = np.where(np.isfinite(x), x, _NEVER)   # percentiles of "never" stay "never" (not nan)
        s = {f"p{q}": float(np.percentile(big, q)) for q in (5, 50, 95)}
        s["max"] = float(np.max(big))
        if target_s is not None:
            s["share_over_target"] = float(np.mean(x > target_s))
        return {k: (None if v >= _NEVER / 2 else v) for k, v in s.items()}

    return {"per_distance": {key: stats(t[:, j]) for j, key in enumerate(distance_labels(distances))},
            "pooled": stats(t.reshape(-1)), "target_s": target_s, "n_scenarios": int(t.shape[0])}
