"""What no controller can beat: a lower bound on the settling time from the plant and the command limits alone.

A step's settling time (:mod:`ngmpc_jax.metrics`) is the time of the first sample after the last
one outside ``r +- band r``, so it is at least the time of the first sample inside the band. Here
each scenario's plant runs from rest under the full command, ``u_max`` for an extending move and
``u_min`` for a retracting one, held from ``k = 0``, through the closed loop's own plant path
(:mod:`ngmpc_jax.plants`: transport delay, PWM quantisation, every perturbation family). The first
sample at which the rod is at or past the band's near edge is its *full-command arrival* (a
controller's rod must get that far before it can be inside the band at all).

On a plant whose rod gets farther the harder it is pushed, no command within the limits gets it
there sooner, so the arrival bounds every controller's settling time from below. On the linear
model that holds exactly when its impulse response is nonnegative (eq. (1): three positive real
poles and a positive gain, so the response is a convolution of positive geometric sequences) and
its command path is monotone (quantiser, delay, dead zone, gain and Coulomb loss are); a model with
a lightly damped complex pair can ring, and there a well-timed reversal may arrive sooner. On the
physics plant it is the physical argument (more supply flow into the driving chamber and more
exhaust from the other push harder), which ``tests/test_bounds.py`` checks: every controller's
closed loop, a bang-bang one included (it meets the bound sample for sample), on exact stick/slip
rigs; and on the linear model, the bound against a plain NumPy loop. A settling target below the
bound on a share of the rigs is out of reach on that share, whatever is tuned.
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
from .scenarios import ScenarioSet, draw_scenarios, perturbation_arrays, perturbation_static, simulated_plant

__all__ = ["full_command_arrival", "arrival_summary"]

_NEVER = 1e300

def _arrival(plant, pert, pstatic, start, r, u, band, steps: int):
    """First sample index ``k`` with the rod at or past the near edge of ``r +- band |r - start|``
    under the constant command ``u`` from rest at ``start``; ``steps`` if it never gets there. (At
    or past, not inside: at full speed the rod can cross a narrow band between two samples.)"""
    pl = plants.prepare(plant)
    d = jnp.abs(r - start)
    sgn = jnp.where(r >= start, 1.0, -1.0)

    def body(c, k):
        xp, first = c
        inside = sgn * (plants.output(pl, xp) - r) >= -band * d
        first = jnp.where((first == steps) & inside, k, first)
        return (plants.step(pl, pert, pstatic, xp, u), first), None

    init = (plants.init(pl, pstatic, start), jnp.asarray(steps, jnp.int32))
    (_, first), _ = jax.lax.scan(body, init, jnp.arange(steps, dtype=jnp.int32))
    return first


def full_command_arrival(cfg, scen: ScenarioSet | None = None, *, n: int | None = None, seed: int = 0) -> np.ndarray:
    """Full-command arrival times (s), ``(n, D)`` for the ``D`` moves of ``experiment.distances_mm``.

    ``scen`` (default: ``draw_scenarios(cfg, n, seed)``, the Monte Carlo's rigs for that seed)
    gives the plants. ``inf`` where the rod never reaches the band within ``experiment.duration_s``.
    A reference profile is refused: after its first step the plant is no longer at rest.
    """
    from .config import ConfigError

    if cfg.experiment.profile:
        raise ConfigError("experiment.profile: the full-command bound is for steps from rest (experiment.distances_mm)")
    if scen is None:
        scen = draw_scenarios(cfg, 1 if n is None else n, seed)
    refs, start = experiment_moves(cfg)
    D = refs.size
    B = scen.n * D
    plant = simulated_plant(cfg, scen, D)
    if start is None:
        start = float(np.asarray(plant.x0).reshape(-1)[0]) * 1e3 if plants.is_physics(plant) else 0.0
    plant, _ = plants.canonical(plant, plant_from_config(cfg.plant), B)
    pert = jax.tree.map(lambda x: jnp.repeat(x, D, axis=0), perturbation_arrays(scen, 0))
    r = jnp.asarray(np.tile(refs, scen.n), jnp.float64)
    u = jnp.where(r >= start, float(cfg.mpc.u_max), float(cfg.mpc.u_min))
    steps, band = int(cfg.steps), float(cfg.experiment.settling_band)
    pstatic = perturbation_static(cfg, scen)
    run = jax.jit(jax.vmap(lambda p, q, ri, ui: _arrival(p, q, pstatic, start, ri, ui, band, steps),
                           in_axes=(plants.batch_axis(plant), 0, 0, 0)))
    first = np.asarray(run(plant, pert, r, u)).reshape(scen.n, D)
    return np.where(first >= steps, math.inf, first * float(cfg.plant.Ts))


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

    return {"per_distance": {f"{float(d):g}": stats(t[:, j]) for j, d in enumerate(distances)},
            "pooled": stats(t.reshape(-1)), "target_s": target_s, "n_scenarios": int(t.shape[0])}
