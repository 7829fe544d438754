"""Scenario sets: distances x perturbation samples (x parameter sets), all from one seed.

Perturbation values are drawn with NumPy's ``Generator`` from
``SeedSequence([seed, family_index])``, one stream per family, for all ``n``
scenarios at once. Scenario ``i`` is the same whatever the chunk size, the batch
layout or the device count. Its measurement-noise stream is the threefry key
``(seed, i)``, folded with the sample index inside the loop.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .config import PERTURBATION_FAMILIES, PHYSICS_ONLY_FAMILIES, Config, Distribution, nominal

__all__ = ["ScenarioSet", "draw_scenarios", "perturbation_static", "perturbation_arrays", "linear_plants", "draw",
           "simulated_plant", "PHYSICS_NOMINAL", "chunks", "distance_labels"]

# Nominal values of the physics plant's perturbation families (from the families table).
PHYSICS_NOMINAL = {name: nominal(name) for name in PHYSICS_ONLY_FAMILIES}


@dataclasses.dataclass
class ScenarioSet:
    """``n`` perturbed plants. ``values[family]`` has shape ``(n,)``; plant matrices
    ``Ap (n, k, k)``, ``Bp (n, k, 1)``, ``Cp (n, 1, k)`` are set only if poles move."""

    seed: int
    n: int
    values: dict
    plant_max_pole: np.ndarray
    Ap: np.ndarray | None = None
    Bp: np.ndarray | None = None
    Cp: np.ndarray | None = None

    def slice(self, start: int, stop: int) -> "ScenarioSet":
        cut = (lambda x: None if x is None else x[start:stop])
        return ScenarioSet(self.seed, stop - start, {k: v[start:stop] for k, v in self.values.items()},
                           self.plant_max_pole[start:stop], cut(self.Ap), cut(self.Bp), cut(self.Cp))


def draw(dist: Distribution, rng: np.random.Generator, n: int, lower: float, integer: bool) -> np.ndarray:
    """``n`` draws; continuous draws are clipped to the family's lower bound."""
    if dist.dist == "fixed":
        out = np.full(n, dist.value)
    elif dist.dist == "uniform":
        if integer:
            out = rng.integers(int(dist.low), int(dist.high) + 1, n).astype(np.float64)
        else:
            out = rng.uniform(dist.low, dist.high, n)
    elif dist.dist == "normal":
        out = rng.normal(dist.mean, dist.std, n)
    elif dist.dist == "lognormal":
        out = rng.lognormal(dist.mean, dist.sigma, n)
    else:
        out = rng.choice(np.asarray(dist.values, np.float64), size=n, p=np.asarray(dist.p))
    return np.maximum(out, lower) if np.isfinite(lower) else out


def draw_scenarios(cfg: Config, n: int, seed: int) -> ScenarioSet:
    """Draw ``n`` perturbed plants from ``cfg.perturbations`` with ``seed``."""
    from .perturbations import displace_poles

    pc = cfg.perturbations
    values = {}
    for i, (name, (_, lower, integer, _)) in enumerate(PERTURBATION_FAMILIES.items()):
        if name == "pole_shift":
            continue
        rng = np.random.default_rng(np.random.SeedSequence([seed, i]))
        values[name] = draw(pc.get(name), rng, n, lower, integer)
    k = cfg.plant.n
    shift = pc.get("pole_shift")
    Ap = Bp = Cp = None
    if shift.is_fixed and shift.value == 0.0:
        poles = np.linalg.eigvals(np.asarray(cfg.plant.Ap))
        max_pole = np.full(n, float(np.max(np.abs(poles))))
        values["pole_shift"] = np.zeros(n)
    else:
        rng = np.random.default_rng(np.random.SeedSequence([seed, list(PERTURBATION_FAMILIES).index("pole_shift")]))
        shifts = np.stack([draw(shift, rng, n, -np.inf, False) for _ in range(k)], axis=1)
        Ap, Bp, Cp, max_pole = displace_poles(cfg.plant.Ap, np.reshape(cfg.plant.Bp, (-1, 1)),
                                              np.reshape(cfg.plant.Cp, (1, -1)), shifts)
        values["pole_shift"] = shifts[:, -1]  # the dominant (largest) pole's shift, for reports
    return ScenarioSet(seed, n, values, max_pole, Ap, Bp, Cp)


def perturbation_static(cfg: Config, scen: ScenarioSet):
    """Switch on exactly the families that vary or differ from nominal."""
    from .perturbations import PerturbationStatic, is_companion

    v = scen.values
    if scen.Ap is not None:
        companion = is_companion(scen.Ap, scen.Bp)
    else:
        companion = is_companion(np.asarray(cfg.plant.Ap), np.reshape(cfg.plant.Bp, (-1, 1)))

    def on(*names):
        return any(bool(np.any(v[name] != nominal(name))) for name in names)

    return PerturbationStatic(
        max_delay=int(np.max(v["delay"])) if scen.n else 0,
        pwm_quantise=cfg.perturbations.pwm_quantise,
        deadzone=on("deadzone_extend", "deadzone_retract"),
        gain=on("gain", "gain_extend", "gain_retract"),
        friction=on("stiction", "coulomb"),
        end_stops=cfg.perturbations.end_stops,
        stroke_mm=cfg.plant.stroke_mm,
        encoder=on("encoder_mm"),
        noise=on("noise_std_mm"),
        companion=companion,
    )


def perturbation_arrays(scen: ScenarioSet, offset: int):
    """The :class:`~ngmpc_jax.perturbations.Perturbation` of a (chunk of a) scenario set.

    ``offset`` is the index of the chunk's first scenario in the whole set (noise keys).
    """
    import jax.numpy as jnp

    from .perturbations import Perturbation

    v = scen.values
    idx = np.arange(offset, offset + scen.n, dtype=np.uint64)
    keys = np.stack([np.full(scen.n, scen.seed & 0xFFFFFFFF, np.uint64), idx & 0xFFFFFFFF], axis=1)
    f = lambda name: jnp.asarray(v[name], jnp.float64)  # noqa: E731
    return Perturbation(f("gain"), f("gain_extend"), f("gain_retract"), f("deadzone_extend"),
                        f("deadzone_retract"), jnp.asarray(v["delay"], jnp.int32), f("stiction"),
                        f("coulomb"), f("encoder_mm"), f("noise_std_mm"), jnp.asarray(keys, jnp.uint32))


def linear_plants(cfg: Config, scen: ScenarioSet):
    """The linear part of each scenario, for the Jury test: ``(Ap, Bp, Cp, gain, delay)``.

    The plant matrices are the scenario's (displaced poles) or the nominal ones; ``gain``
    is ``gain * max(gain_extend, gain_retract)`` (the larger of the two directions), and
    ``delay`` is in whole samples. Dead-zone, friction and quantisation are nonlinear and
    left to simulation.
    """
    v = scen.values
    gain = v["gain"] * np.maximum(v["gain_extend"], v["gain_retract"])
    Ap = scen.Ap if scen.Ap is not None else np.asarray(cfg.plant.Ap, np.float64)
    Bp = scen.Bp if scen.Bp is not None else np.reshape(np.asarray(cfg.plant.Bp, np.float64), (-1, 1))
    Cp = scen.Cp if scen.Cp is not None else np.reshape(np.asarray(cfg.plant.Cp, np.float64), (1, -1))
    return Ap, Bp, Cp, gain, v["delay"].astype(int)



def simulated_plant(cfg: Config, scen: ScenarioSet | None = None, n_dist: int = 1, *, friction: str | None = None):
    """The plant the rollout simulates for ``scen`` (each scenario repeated ``n_dist`` times,
    scenario-major), or the nominal plant for ``scen = None``.

    ``plant.kind = "arx"``: the identified model, one per scenario where poles move
    (:class:`~ngmpc_jax.model.Plant`); ``"physics"``: a :class:`~ngmpc_jax.physics.PhysicsPlant`
    with the scenario's payload, supply, friction and conductance (``friction`` overrides
    ``physics_plant.friction``, e.g. ``"smooth"`` for gradients).
    """
    import jax.numpy as jnp

    from .model import Plant, plant_from_config

    if cfg.plant.kind == "physics":
        from .physics import physics_plant

        if scen is None:
            vals = dict(PHYSICS_NOMINAL)
        else:
            vals = {k: jnp.asarray(np.repeat(scen.values[k], n_dist)) for k in PHYSICS_NOMINAL}
        return physics_plant(cfg.physics_plant, stroke_mm=cfg.plant.stroke_mm,
                             supply_pressure_MPa=cfg.plant.supply_pressure_MPa, Ts=cfg.plant.Ts,
                             friction=friction, **vals)
    if scen is None or scen.Ap is None:
        return plant_from_config(cfg.plant)
    rep = lambda x: jnp.asarray(np.repeat(x, n_dist, axis=0))  # noqa: E731
    return Plant(rep(scen.Ap), rep(scen.Bp), rep(scen.Cp))


def distance_labels(dist) -> list:
    """Column labels of the distances (``50``; a repeated move gets ``#2``, ``#3`` ...)."""
    seen, out = {}, []
    for d in dist:
        key = f"{d:g}"
        seen[key] = seen.get(key, 0) + 1
        out.append(key if seen[key] == 1 else f"{key}#{seen[key]}")
    return out


def chunks(n: int, chunk_size: int):
    """The Monte Carlo's chunks of ``n`` scenarios: ``(start, stop, first)`` per chunk, where
    ``[start, stop)`` are the scenarios it scores and ``[first, stop)`` those it runs.

    All chunks run the same number of scenarios, so the rollout compiles once: as many chunks as
    ``chunk_size`` needs, of equal size ``ceil(n / chunks)``; the last one, short by fewer
    scenarios than there are chunks, starts early and runs again a few scenarios of the chunk
    before it (a scenario's numbers do not depend on the batch it runs in). ``chunk_size`` 16384
    and ``n`` 10^6: 62 chunks of 16130, the last one running 60 scenarios twice; before, 61 of
    16384 and one of 576, two programs per device.
    """
    count = -(-n // chunk_size)
    size = -(-n // count) if n else 0
    for c in range(count):
        start, stop = c * size, min(n, (c + 1) * size)
        yield start, stop, max(0, stop - size)
