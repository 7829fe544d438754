"""Config-level entry points: what the CLI asks of the library, as plain data.

``design_summary(cfg)`` reports the design of eqs. (9)-(24) and its stability;
``simulate(cfg, ...)`` runs the step experiments of the paper's section 5 and
returns the metrics of :mod:`ngmpc_jax.metrics` per distance.
"""

from __future__ import annotations

from . import _x64  # noqa: F401  (float64 on)

import math

import jax.numpy as jnp
import numpy as np

from .config import Config, ConfigError
from .design import make_design, params_from_config, static_from_config
from .metrics import METRIC_NAMES
from .model import plant_from_config
from .scenarios import simulated_plant
from .nonlinear_gain import k_nl_max
from .closed_loop import rollout
from .stability import closed_loop_matrix, knl_stability_bound, perturbed_loop_stable, spectral_radius

__all__ = ["design_summary", "simulate", "CONTROLLERS", "ENGINES"]

CONTROLLERS = ("ng-cmpc", "cmpc", "mpc", "pi", "pfc-o")
ENGINES = ("jax", "realtime")


def _list(x):
    return np.asarray(x, dtype=np.float64).tolist()


def design_summary(cfg: Config) -> dict:
    """The design as JSON-ready data (keys of ``ngmpc design --json``)."""
    plant = plant_from_config(cfg.plant)
    params = params_from_config(cfg)
    d = make_design(plant, params, static_from_config(cfg))
    eig = np.linalg.eigvals(np.asarray(d.A))
    knl_max = float(k_nl_max(params.k, params.e_max))
    return {
        "A": _list(d.A),
        "B": _list(d.B),
        "C": _list(d.C),
        "eigenvalues": _eigen_list(eig),
        "Al": _list(d.Al),
        "L0": _list(d.L0),
        "Omega": _list(d.Omega),
        "Psi": _list(d.Psi),
        "K_mpc": _list(d.K_mpc),
        "K_obs": _list(d.K_obs),
        "k_nl_at_e_max": knl_max,
        "knl_stability_bound": round(knl_stability_bound(plant, d, tol=1e-4), 2),
        "closed_loop_spectral_radius": float(spectral_radius(closed_loop_matrix(plant, d, 1.0))),
        "closed_loop_spectral_radius_at_k_nl_max": float(spectral_radius(closed_loop_matrix(plant, d, knl_max))),
        "jury_stable": {"at_k_nl_1": bool(_jury_nominal(cfg, d, 1.0)), "at_k_nl_max": bool(_jury_nominal(cfg, d, knl_max))},
        "robust_stability": robust_stability(cfg, d, knl_max),
    }


def _jury_nominal(cfg: Config, d, g: float) -> bool:
    Ap, Bp, Cp = (np.asarray(x, np.float64) for x in (cfg.plant.Ap, cfg.plant.Bp, cfg.plant.Cp))
    return bool(perturbed_loop_stable(d, Ap, Bp.reshape(-1, 1), Cp.reshape(1, -1), [1.0], [0], g=g)[0])


def robust_stability(cfg: Config, d, knl_max: float, n: int = 1000, seed: int = 0) -> dict:
    """Jury test of the linear loop over ``n`` perturbed linear plants (gain, poles, delay of
    ``[perturbations]``), at ``k_nl = 1`` and at ``k_nl(e_max)``; the gain margin is the
    largest uniform extra plant gain (to 0.01) at which every sampled plant stays stable."""
    from .scenarios import draw_scenarios, linear_plants

    Ap, Bp, Cp, gain, delay = linear_plants(cfg, draw_scenarios(cfg, n, seed))
    frac = lambda g, scale=1.0: float(np.mean(perturbed_loop_stable(d, Ap, Bp, Cp, gain * scale, delay, g=g)))  # noqa: E731
    lo, hi = 0.0, 1.0
    if frac(1.0, 1.0) == 1.0:
        lo, hi = 1.0, 2.0
        while frac(1.0, hi) == 1.0 and hi < 1e3:
            lo, hi = hi, 2 * hi
        while hi - lo > 0.005:
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if frac(1.0, mid) == 1.0 else (lo, mid)
    return {"n_plants": n, "seed": seed, "stable_fraction_at_k_nl_1": frac(1.0),
            "stable_fraction_at_k_nl_max": frac(knl_max), "gain_margin": round(lo, 2)}


def _eigen_list(eig) -> list:
    """Eigenvalues sorted ascending: floats when real, ``[re, im]`` pairs otherwise."""
    eig = sorted(eig, key=lambda v: (v.real, v.imag))
    if all(abs(v.imag) < 1e-12 for v in eig):
        return [float(v.real) for v in eig]
    return [[float(v.real), float(v.imag)] for v in eig]


def _finite_or_none(v: float):
    v = float(v)
    return None if math.isnan(v) else v


def simulate(cfg: Config, *, controller: str = "ng-cmpc", distances_mm=None,
             trajectories: bool = False, engine: str = "jax") -> dict:
    """Run the step experiments; JSON-ready ``{"controller", "results": [...]}``.

    ``engine="jax"`` runs the batched rollout; ``engine="realtime"`` runs the
    NumPy + piqp :class:`~ngmpc_jax.realtime.RealtimeController` in a plain
    loop against a NumPy plant. Both report the same metrics.
    """
    if controller not in CONTROLLERS:
        raise ConfigError(f"--controller must be one of {', '.join(CONTROLLERS)}, got {controller!r}")
    if engine not in ENGINES:
        raise ConfigError(f"--engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    dist = list(cfg.experiment.distances_mm if not distances_mm else distances_mm)
    for x in dist:
        if not (0.0 < x <= cfg.plant.stroke_mm) or not math.isfinite(x):
            raise ConfigError(f"--distance must be in (0, {cfg.plant.stroke_mm:g}] mm (the stroke), got {x:g}")
    if engine == "realtime":
        if cfg.plant.kind == "physics":
            raise ConfigError("--engine realtime simulates the identified model only; plant.kind is 'physics'")
        if controller in ("pi", "pfc-o", "mpc"):
            raise ConfigError(f"--engine realtime runs NG-CMPC and CMPC only, not {controller}")
        return _simulate_realtime(cfg, controller, dist, trajectories)
    if controller in ("pi", "pfc-o"):
        res = _baseline(cfg, controller, dist, trajectories)
    else:
        res = rollout(params_from_config(cfg, controller=controller), jnp.asarray(dist, jnp.float64),
                      simulated_plant(cfg), plant_from_config(cfg.plant),
                      static=static_from_config(cfg, controller=controller), steps=cfg.steps, Ts=cfg.plant.Ts,
                      band=cfg.experiment.settling_band, dtype=cfg.experiment.dtype,
                      trajectories=trajectories)
    results = []
    for i, r in enumerate(dist):
        row = {"distance_mm": float(r)}
        for name in METRIC_NAMES:
            row[name] = _finite_or_none(getattr(res.metrics, name)[i])
        if trajectories:
            row["y_mm"] = np.asarray(res.ys[i], np.float64).tolist()
            row["u_pwm"] = np.asarray(res.us[i], np.float64).tolist()
        results.append(row)
    return {"controller": controller, "results": results}


def _baseline(cfg: Config, controller: str, dist: list, trajectories: bool):
    from .baselines import baseline_rollout, pfc_params_from_config, pi_params_from_config

    params = pi_params_from_config(cfg) if controller == "pi" else pfc_params_from_config(cfg)
    return baseline_rollout(controller, params, jnp.asarray(dist, jnp.float64), simulated_plant(cfg),
                            plant_from_config(cfg.plant), steps=cfg.steps, Ts=cfg.plant.Ts, band=cfg.experiment.settling_band, u_min=cfg.mpc.u_min,
                            u_max=cfg.mpc.u_max, coincidence=cfg.pfc_o.coincidence, anti_windup=cfg.pi.anti_windup,
                            dtype=cfg.experiment.dtype, trajectories=trajectories)


def _simulate_realtime(cfg: Config, controller: str, dist: list, trajectories: bool) -> dict:
    from .metrics import step_metrics_np
    from .realtime import RealtimeController, simulate_plant_loop

    plant = plant_from_config(cfg.plant)
    params = params_from_config(cfg, controller=controller)
    static = static_from_config(cfg)
    ctl = RealtimeController.from_design(make_design(plant, params, static), params, static)
    results = []
    for r in dist:
        ys, us = simulate_plant_loop(ctl, cfg.plant.Ap, cfg.plant.Bp, cfg.plant.Cp, float(r), cfg.steps)
        m = step_metrics_np(ys, us, float(r), cfg.plant.Ts, cfg.experiment.settling_band)
        row = {"distance_mm": float(r), **{k: _finite_or_none(v) for k, v in m.items()}}
        if trajectories:
            row["y_mm"] = ys.tolist()
            row["u_pwm"] = us.tolist()
        results.append(row)
    return {"controller": controller, "results": results}


def montecarlo_params(cfg: Config, controller: str, gains_path: str | None):
    """Controller parameters for a Monte Carlo run: the config's, or those of ``gains_path``.

    ``gains_path`` is a config file (a tuned.toml, say); its ``nonlinear_gain``,
    ``mpc.R``, ``mpc.alpha`` and ``observer.poles`` (or, for ``pi`` and ``pfc-o``, its ``[pi]``
    or ``[pfc_o]``) are used with this config's plant, horizons and perturbations.
    """
    from .config import load_config

    src = cfg
    if controller in ("pi", "pfc-o"):
        from .baselines import pfc_params_from_config, pi_params_from_config

        if gains_path is not None:
            src = load_config(gains_path)
        return pi_params_from_config(src) if controller == "pi" else pfc_params_from_config(src)
    if gains_path is not None:
        src = load_config(gains_path)
        if src.mpc.N != cfg.mpc.N or src.mpc.Np != cfg.mpc.Np or len(src.observer.poles) != len(cfg.observer.poles):
            raise ConfigError(f"{gains_path}: mpc.N, mpc.Np and the number of observer poles must match {cfg.source}")
    return params_from_config(src, controller=controller)
