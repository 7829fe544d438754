"""The tuner's scenario batch: distances x (nominal plant + perturbed plants), fixed once.

The objective is a sample average over a fixed batch (a sample-average
approximation): the batch is drawn once from ``tuning.seed`` and every step of the
tuner sees the same scenarios, so the objective is a deterministic function of the
parameters and the same seed gives the same tuned gains.

Scenario ``0`` is the nominal plant; scenarios ``1 .. n_plants`` are draws of
``[perturbations]`` (see :mod:`ngmpc_jax.scenarios`). Each runs at every distance of
``experiment.distances_mm``, so the batch has ``(n_plants + 1) * n_distances`` rows,
scenario-major.

Differentiable stand-ins for the quantisers. Rounding has zero derivative almost
everywhere, so a loss through ``round(y / q) q`` or ``round(u)`` gives the tuner no
signal about what happens between quantisation steps. In the tuning batch (only) the
encoder quantiser is replaced by its additive-noise model: uniform rounding error of
variance ``q^2 / 12``, merged into the Gaussian measurement noise as
``noise_std = sqrt(noise_std^2 + q^2 / 12)``; PWM rounding is switched off. The
held-out Monte Carlo of the report runs the real quantisers.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ngmpc_jax.config import Config, nominal
from ngmpc_jax.loop import experiment_rows
from ngmpc_jax.model import Plant, plant_from_config
from ngmpc_jax.perturbations import Perturbation, PerturbationStatic
from ngmpc_jax.scenarios import (ScenarioSet, draw_scenarios, linear_plants, perturbation_arrays,
                                 perturbation_static, simulated_plant)

__all__ = ["TuningBatch", "make_batch", "differentiable_scenarios"]


@dataclasses.dataclass(frozen=True)
class TuningBatch:
    """Arrays of one batch (leading axis ``B``) and the static switches that go with them."""

    distances_mm: jax.Array          # (B,) the references r = experiment.start_mm + distance
    plant: object                    # Plant, batched (B, n, n) or nominal; or a PhysicsPlant with (B,) leaves
    design_plant: Plant              # the nominal model the controller is designed on
    perturbation: Perturbation       # each leaf (B,)
    pstatic: PerturbationStatic
    n_plants: int                    # perturbed plants (the nominal one not counted)
    n_distances: int
    linear: dict | None = None       # the batch's linearised plants (Ap, Bp, Cp, gain, delay), one per plant
    max_delay: int = 0               # (linear plant only; None for the physics plant)
    start_mm: float | None = None    # experiment.start_mm (None: 0, or the physics plant's own start)

    @property
    def size(self) -> int:
        """Metric rows: ``(n_plants + 1) * n_distances`` (a profile's steps count as distances)."""
        return (self.n_plants + 1) * self.n_distances

    def data(self) -> dict:
        """The arrays, as the explicit ``data`` argument of a loss (not captured as constants)."""
        d = {"distances_mm": self.distances_mm, "perturbation": self.perturbation, "plant": self.plant,
             "design_plant": self.design_plant}
        if self.linear is not None:
            d["linear"] = self.linear
        return d


def differentiable_scenarios(scen: ScenarioSet) -> ScenarioSet:
    """The encoder quantiser as additive noise (module docstring); other values unchanged."""
    v = dict(scen.values)
    q = v["encoder_mm"]
    v["noise_std_mm"] = np.sqrt(v["noise_std_mm"] ** 2 + q**2 / 12.0)
    v["encoder_mm"] = np.zeros_like(q)
    return dataclasses.replace(scen, values=v)


def _with_nominal(cfg: Config, scen: ScenarioSet) -> ScenarioSet:
    """Prepend the nominal plant (no perturbation, no noise) as scenario 0."""
    v = {k: np.concatenate([[nominal(k)], x]) for k, x in scen.values.items()}
    max_pole = float(np.max(np.abs(np.linalg.eigvals(np.asarray(cfg.plant.Ap)))))
    out = ScenarioSet(scen.seed, scen.n + 1, v, np.concatenate([[max_pole], scen.plant_max_pole]))
    if scen.Ap is not None:
        Ap0 = np.asarray(cfg.plant.Ap, np.float64)[None]
        Bp0 = np.reshape(np.asarray(cfg.plant.Bp, np.float64), (1, -1, 1))
        Cp0 = np.reshape(np.asarray(cfg.plant.Cp, np.float64), (1, 1, -1))
        out = dataclasses.replace(out, Ap=np.concatenate([Ap0, scen.Ap]), Bp=np.concatenate([Bp0, scen.Bp]),
                                  Cp=np.concatenate([Cp0, scen.Cp]))
    return out


def make_batch(cfg: Config, n_plants: int, seed: int, *, differentiable: bool = True,
               friction: str | None = None) -> TuningBatch:
    """The nominal plant and ``n_plants`` perturbed ones from ``seed``, at every configured distance.

    ``friction``: the physics plant's friction in the batch (default ``tuning.batch_friction``)."""
    scen = draw_scenarios(cfg, n_plants, seed)
    if differentiable:
        scen = differentiable_scenarios(scen)
    scen = _with_nominal(cfg, scen)
    pstatic = perturbation_static(cfg, scen)
    if differentiable:
        pstatic = dataclasses.replace(pstatic, pwm_quantise=False, encoder=False)
    refs, start, rows, nd = experiment_rows(cfg)   # rows per plant; nd metric rows (distances, or profile steps)
    pert = jax.tree.map(lambda x: jnp.repeat(x, rows, axis=0), perturbation_arrays(scen, 0))
    nominal = plant_from_config(cfg.plant)
    # The physics plant's exact stick/slip makes the loss discontinuous in the gains: by default tune on LuGre
    # friction, a smooth ODE whose bristles still hold the rod (so the batch sees sticking; the tanh could not).
    # tuning.batch_friction = "exact" (population search only) runs the held-out acceptance's own breakaway.
    friction = (friction or cfg.tuning.batch_friction) if differentiable else None
    plant = simulated_plant(cfg, scen, rows, friction=friction)
    linear, max_delay = None, 0
    if cfg.plant.kind == "arx":  # the Jury test's view of each plant, for the robust-stability term
        Ap, Bp, Cp, gain, delay = linear_plants(cfg, scen)
        S = scen.n
        linear = {"Ap": jnp.asarray(np.broadcast_to(Ap, (S,) + np.shape(Ap)[-2:])),
                  "Bp": jnp.asarray(np.broadcast_to(Bp, (S,) + np.shape(Bp)[-2:])),
                  "Cp": jnp.asarray(np.broadcast_to(Cp, (S,) + np.shape(Cp)[-2:])),
                  "gain": jnp.asarray(gain, jnp.float64), "delay": jnp.asarray(delay, jnp.int32)}
        max_delay = int(np.max(delay)) if S else 0
    return TuningBatch(jnp.asarray(np.tile(refs, scen.n)), plant, nominal, pert, pstatic, n_plants, nd, linear,
                       max_delay, start)
