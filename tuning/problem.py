"""A tuning problem from a config: scenario batch, parameter map, objective, certification.

:func:`make_problem` turns a validated config into everything the tuners need;
:meth:`TuningProblem.loss` is the objective of one (unconstrained) ``theta``,
differentiable end to end (parameter map -> design -> closed loop -> smooth metrics
-> aggregation, plus the noise and stability terms of :mod:`tuning.objective`).
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from ngmpc_jax.closed_loop import rollout
from ngmpc_jax.config import Config, ConfigError
from ngmpc_jax.config.rules import tuned_options, tuning_horizon
from ngmpc_jax.design import Params, make_design, params_from_config
from ngmpc_jax.limits import PWM_LIMIT
from ngmpc_jax.loop import LoopSpec

from .batch import TuningBatch, make_batch
from .objective import (ObjectiveSettings, Terms, aggregate, noise_gain, robust_radius, scenario_loss,
                        stability_penalty, stability_radii)
from .params import OFF_AT_ZERO, TuningSpace, to_params, to_theta

__all__ = ["TuningProblem", "make_problem", "objective_settings"]


def objective_settings(cfg: Config) -> ObjectiveSettings:
    t = cfg.tuning
    pc = cfg.perturbations
    noise = pc.get("noise_std_mm")
    enc = pc.get("encoder_mm")
    sigma = math.hypot(noise.value if noise.is_fixed else _mean(noise), (enc.value if enc.is_fixed else 0.0) / math.sqrt(12.0))
    return ObjectiveSettings.from_config(t, noise_std_mm=sigma)


def _mean(d) -> float:
    return {"uniform": lambda: 0.5 * (d.low + d.high), "normal": lambda: d.mean,
            "lognormal": lambda: math.exp(d.mean + 0.5 * d.sigma**2),
            "choice": lambda: float(np.dot(d.values, d.p))}[d.dist]()


@dataclasses.dataclass(frozen=True)
class TuningProblem:
    cfg: Config
    space: TuningSpace
    settings: ObjectiveSettings
    batch: TuningBatch
    base: Params
    loop: LoopSpec          # the tuning batch's closed loop (its horizon, dtype and checkpointing)

    @property
    def static(self):
        return self.loop.static

    @property
    def steps(self) -> int:
        return self.loop.steps

    @property
    def dtype(self) -> str:
        return self.loop.dtype

    @property
    def remat(self) -> int:
        return self.loop.remat

    def params(self, theta) -> Params:
        return to_params(theta, self.base, self.space)

    def theta0(self) -> dict:
        return to_theta(self.base, self.space)

    def data(self) -> dict:
        """The batch's arrays, passed to :meth:`loss` as an argument (not captured as constants).

        They stay on the default device: sharding this small batch (a few hundred
        scenarios) over host devices made a tuner step 7x slower here (the partitioned
        backward scan communicates every sample), while placing restarts on separate
        devices gained only 10 %. Large studies scale through the Monte Carlo instead.
        """
        return self.batch.data()

    def loss(self, theta, data: dict) -> tuple:
        """``(objective, Terms)`` of one ``theta`` (traceable; no leading restart axis)."""
        return self.loss_of_params(self.params(theta), data)

    def rollout(self, p: Params, data: dict, **kw):
        """The batch's closed loop under ``p`` (``kw`` replace fields of :attr:`loop`)."""
        return rollout(self.loop.replace(**kw) if kw else self.loop, p, data["distances_mm"], data["plant"],
                       data["design_plant"], perturbation=data["perturbation"], perturbation_static=self.batch.pstatic,
                       start_mm=self.batch.start_mm)

    def loss_of_params(self, p: Params, data: dict) -> tuple:
        """``(objective, Terms)`` of physical parameters ``p``."""
        loss, terms, _ = self.evaluate(p, data)
        return loss, terms

    def evaluate(self, p: Params, data: dict) -> tuple:
        """``(objective, Terms, RolloutResult)``: the objective and the rollout it came from
        (whose exact metrics the grid search reports)."""
        s = self.settings
        b = self.batch
        res = self.rollout(p, data)
        per = scenario_loss(res.smooth, s.weights).astype(jnp.float64)
        perf = aggregate(per, s.aggregation, beta=s.cvar_beta, tau=s.smooth_max_tau)
        design = make_design(b.design_plant, p, self.static)
        rho, rho_knl = stability_radii(design, p, s.knl_margin)
        pen = s.weights.stability * stability_penalty(rho, rho_knl, s.spectral_radius_margin)
        rho_rob = jnp.zeros((), jnp.float64)
        if "linear" in data:
            rho_rob = robust_radius(design, data["linear"], b.max_delay)
            pen = pen + s.weights.stability * (jnp.maximum(rho_rob - (1.0 - s.spectral_radius_margin), 0.0)
                                               / s.spectral_radius_margin) ** 2
        u_std = s.noise_std_mm * noise_gain(b.design_plant, design)
        noise = s.weights.noise * 100.0 * u_std / PWM_LIMIT
        loss = perf + noise + pen
        return loss, Terms(loss, perf, noise, pen, rho, rho_knl, u_std, rho_rob), res

    def certified(self, terms: Terms):
        """Traceable: nominal radius and k_nl margin both met (see :mod:`tuning.objective`)."""
        lim = 1.0 - self.settings.spectral_radius_margin
        return (terms.rho <= lim) & (terms.rho_knl <= lim) & jnp.isfinite(terms.loss)


def make_problem(cfg: Config, *, n_plants: int | None = None, seed: int | None = None,
                 steps: int | None = None, smooth: bool | None = None) -> TuningProblem:
    """The problem of ``cfg.tuning`` (``n_plants``, ``seed``, ``steps`` override it, for tests).

    ``smooth``: run the anti-hunting options' smooth forms (dead band and compensation blended over
    ``anti_hunting.*_smooth_mm``), so that gradients reach their widths; default: where a gradient is
    taken (``tuning.method`` gradient or hybrid). Otherwise the exact rules of the exported controller.
    """
    t = cfg.tuning
    if smooth is None:
        smooth = t.method != "population"
    tuned_options(cfg)   # before the bounds: an option that is off says so, not that its start is on a bound
    try:
        space = TuningSpace.from_config(t)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    base = params_from_config(cfg)
    for name in space.tuned:
        lo, hi = getattr(space, name)
        v = np.atleast_1d(np.asarray(getattr(base, name)))
        src = {"k": "nonlinear_gain.k", "e_max": "nonlinear_gain.e_max", "R": "mpc.R", "alpha": "mpc.alpha",
               "poles": "observer.poles", "deadband_mm": "anti_hunting.deadband_mm",
               "u_comp_pwm": "anti_hunting.u_comp_pwm"}[name]
        if name in OFF_AT_ZERO and lo == 0.0 and np.all(v == 0.0):
            continue   # the option's start is "off"; the search starts just inside the bound (params.to_theta)
        if np.any(v <= lo) or np.any(v >= hi):
            raise ConfigError(f"tuning.{name} bounds [{lo:g}, {hi:g}] must strictly contain the start "
                              f"{src} = {_show(v)}" + (" (a start of 0, off, needs a lower bound of 0)"
                                                       if name in OFF_AT_ZERO and np.all(v == 0.0) else ""))
    tuning_horizon(cfg)
    batch = make_batch(cfg, t.n_plants if n_plants is None else n_plants, t.seed if seed is None else seed)
    if steps is not None:
        T = int(steps)
    elif t.duration_s is not None:
        T = int(round(t.duration_s / cfg.plant.Ts))
    else:
        T = cfg.steps
    # Checkpointed scan blocks (see ngmpc_jax.closed_loop.rollout): on the paper's problem a
    # reverse-mode step took 0.14 s with blocks of 10 samples and 0.20 s without, and at
    # 4096 scenarios peak memory fell from 2.8 GB to 0.9 GB (benchmarks/gradient.py).
    k = t.checkpoint_every
    remat = k if k and T % k == 0 and T > k else 0
    loop = LoopSpec.from_config(cfg, "ng-cmpc", steps=T, dtype=t.dtype, remat=remat)
    if loop.static.anti_hunting and smooth:   # the smooth forms of the options, so that gradients reach them
        loop = loop.replace(static=dataclasses.replace(loop.static, smooth_anti_hunting=True))
    prob = TuningProblem(cfg, space, objective_settings(cfg), batch, base, loop)
    try:
        prob.theta0()
    except ValueError as exc:
        raise ConfigError(f"observer.poles: {exc}") from None
    return prob


def _show(v) -> str:
    v = np.asarray(v, np.float64)
    return f"{float(v[0]):g}" if v.size == 1 else "[" + ", ".join(f"{x:g}" for x in v) + "]"
