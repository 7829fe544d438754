"""The rules that join fields, each a small function.

A section rule takes the section's parsed values ``s`` (a dict it may normalise) and the
sections parsed before it ``c``; :data:`SHAPE_RULES` run before the fields' own rules,
:data:`SECTION_RULES` after them, :data:`CONFIG_RULES` on the whole :class:`Config`. Model maths
comes from :mod:`ngmpc_jax.model` (rank tests, the step response PFC-O's design uses).
"""

from __future__ import annotations

import math

import numpy as np

from .schema import (DELAY_MAX, DISTANCES_MAX, LINEAR_ONLY_FAMILIES, PHYSICS_ONLY_FAMILIES, PLANT_MAX_ORDER, Config,
                     ConfigError, PlantConfig, SafetyConfig, nominal, safety_ranges)
from .values import _check, _fmt

__all__ = ["SHAPE_RULES", "SECTION_RULES", "CONFIG_RULES", "spectral_radius"]


def _plant_order(s, c):
    n = len(s["Ap"])
    if n > PLANT_MAX_ORDER:
        raise ConfigError(f"plant.Ap must be at most {PLANT_MAX_ORDER} x {PLANT_MAX_ORDER} (the model's order), "
                          f"got {n} x {n}")
    for name in ("Bp", "Cp"):
        if len(s[name]) != n:
            raise ConfigError(f"plant.{name} must have {n} entries to match plant.Ap ({n} x {n}), got {len(s[name])}")


def _plant_rank(s, c):
    """Rank tests of the plant and of the augmented model (eqs. 4-9)."""
    from .. import model

    Ap, Bp, Cp = (np.asarray(s[k], dtype=float) for k in ("Ap", "Bp", "Cp"))
    try:
        with np.errstate(over="raise", invalid="raise"):
            A, B, C = model.augment_np(Ap, Bp.reshape(-1, 1), Cp.reshape(1, -1))
            observable, controllable = model.is_observable_np(A, C), model.is_controllable_np(A, B)
    except (FloatingPointError, np.linalg.LinAlgError):
        raise ConfigError("plant: the augmented model's rank tests overflow; scale plant.Ap, plant.Bp and "
                          "plant.Cp") from None
    if not observable:
        raise ConfigError("plant: the augmented model (eq. 9) is not observable from y, "
                          "so no observer can be placed; check plant.Ap and plant.Cp")
    if not controllable:
        raise ConfigError("plant: the augmented model (eq. 9) is not controllable from du; "
                          "check plant.Ap and plant.Bp (a zero at z = 1 cancels the integrator)")


def _mpc_limits(s, c):
    _check(s["Np"] >= s["N"], "mpc.Np", f">= mpc.N ({s['N']})", s["Np"])
    _check(s["u_min"] < s["u_max"], "mpc.u_min", f"< mpc.u_max ({_fmt(s['u_max'])})", s["u_min"])
    _check(s["u_min"] <= 0.0 <= s["u_max"], "mpc.u_min", "<= 0 <= mpc.u_max (u = 0 holds the rod)", s["u_min"])
    _check(s["n_constrained"] <= s["Np"], "mpc.n_constrained", f"<= mpc.Np ({s['Np']}), the prediction horizon",
           s["n_constrained"])
    if s["du_min"] is not None and s["du_max"] is not None:
        _check(s["du_min"] < s["du_max"], "mpc.du_min", f"< mpc.du_max ({_fmt(s['du_max'])})", s["du_min"])


def _poles_per_state(section, key, n, what):
    def rule(s, c):
        if len(s[key]) != n(c):
            raise ConfigError(f"{section}.{key} must have one pole per {what} ({n(c)}), got {len(s[key])}")
    return rule


def _distinct(field, why=""):
    def rule(s, c):
        p = s[field.rpartition(".")[2]]
        if len(set(p)) != len(p):
            raise ConfigError(f"{field} must be distinct{why}")
    return rule


def _gain_finite(s, c):
    _check(s["k"] * s["e_max"] <= 50.0, "nonlinear_gain.k",
           f"<= 50 / e_max ({_fmt(50.0 / s['e_max'])}) so cosh(k e_max) stays finite", s["k"])


def _experiment_fits(s, c):
    stroke, Ts, dist, dur = c["plant"].stroke_mm, c["plant"].Ts, s["distances_mm"], s["duration_s"]
    if not dist:
        raise ConfigError("experiment.distances_mm must not be empty")
    if len(dist) > DISTANCES_MAX:
        raise ConfigError(f"experiment.distances_mm must hold at most {DISTANCES_MAX} distances, got {len(dist)}")
    start = s.get("start_mm", 0.0)
    _check(math.isfinite(start) and 0.0 <= start <= stroke, "experiment.start_mm",
           f"inside the stroke [0, {_fmt(stroke)}] mm", start)
    for i, x in enumerate(dist):
        if start == 0.0:
            _check(0.0 < x <= stroke, f"experiment.distances_mm[{i}]", f"in (0, {_fmt(stroke)}] mm (the stroke)", x)
        else:
            _check(x != 0.0 and 0.0 <= start + x <= stroke, f"experiment.distances_mm[{i}]",
                   f"non-zero, with start_mm + distance inside the stroke [0, {_fmt(stroke)}] mm "
                   f"(start_mm = {_fmt(start)})", x)
    prof = s.get("profile", ())
    if len(prof) > DISTANCES_MAX:
        raise ConfigError(f"experiment.profile must hold at most {DISTANCES_MAX} steps, got {len(prof)}")
    prev_t, prev_r = None, start
    for i, (t, r) in enumerate(prof):
        key = f"experiment.profile[{i}]"
        if i == 0:
            _check(t == 0.0, key, "to start at time 0 ([0, r_mm])", [t, r])
        else:
            _check(t >= prev_t + 2 * Ts, key, f"at least 2 samples ({_fmt(2 * Ts)} s) after the step before "
                   f"(at {_fmt(prev_t)} s)", [t, r])
        _check(t + 2 * Ts <= dur, key, f"at least 2 samples before the end of the experiment "
               f"(experiment.duration_s = {_fmt(dur)})", [t, r])
        _check(0.0 <= r <= stroke and r != prev_r, key, f"a move (r_mm != {_fmt(prev_r)}, the reference before "
               f"it) inside the stroke [0, {_fmt(stroke)}] mm", [t, r])
        prev_t, prev_r = t, r
    _check(dur / Ts >= 2, "experiment.duration_s", f">= 2 samples ({_fmt(2 * Ts)} s)", dur)
    _check(dur / Ts <= 10_000_000, "experiment.duration_s", f"<= 1e7 samples ({_fmt(1e7 * Ts)} s)", dur)


def _seeds_differ(s, c):
    if s["holdout_seed"] == s["seed"]:
        raise ConfigError(f"tuning.holdout_seed must differ from tuning.seed ({s['seed']}): "
                          "the held-out Monte Carlo must use draws the tuner never saw")
    batches = s["batches"]
    seeds = range(s["seed"], s["seed"] + batches)   # the batches' seeds: seed, seed + 1, ...
    if seeds[-1] > 2**32 - 1:
        raise ConfigError(f"tuning.seed = {s['seed']} with tuning.batches = {batches}: the last batch's seed "
                          f"{seeds[-1]} is past 2^32 - 1")
    unseen = {s["holdout_seed"]: "tuning.holdout_seed", s["holdout_seed"] + 1: "tuning.holdout_seed + 1"}
    if batches > 1:   # the validation runs only with several searches
        if s["validation_seed"] in unseen:
            raise ConfigError(f"tuning.validation_seed = {s['validation_seed']} is the seed of the held-out Monte Carlo "
                              f"(tuning.holdout_seed {s['holdout_seed']}, and + 1 for its widened plants): the held-out "
                              "plants must not be the ones that chose the gains")
        unseen[s["validation_seed"]] = "tuning.validation_seed"
    for seed, key in unseen.items():
        if seed in seeds and batches > 1:
            raise ConfigError(f"{key} = {seed} is the seed of one of the tuning.batches = {batches} batches "
                              f"(tuning.seed {s['seed']} to {seeds[-1]}): its Monte Carlo must use draws the tuner "
                              "never saw")
        if seed in seeds:
            raise ConfigError(f"tuning.seed = {seed} is {key}, the seed of the held-out Monte Carlo's widened plants: "
                              "they must be draws the tuner never saw")


def _batch_friction(s, c):
    plant = c.get("plant")
    if plant is not None and plant.kind != "physics":
        return   # the linear plant has no friction model to choose
    if s["batch_friction"] == "exact" and s["method"] != "population":
        raise ConfigError(f"tuning.batch_friction = 'exact' needs tuning.method = 'population', got "
                          f"{s['method']!r}: exact stick/slip makes the loss a step function of the gains, "
                          "with no gradient to follow (or set tuning.batch_friction = 'lugre')")


def _grid_size(s, c):
    key = c["key"]
    if s["mode"] == "random":
        for a in s["axes"]:
            if a.values is not None:
                raise ConfigError(f"{key}.{a.name} must be {{low, high, n, scale}} in mode = 'random' "
                                  "(random samples are drawn inside [low, high])")
    else:
        size = int(np.prod([a.points().size for a in s["axes"]]))
        _check(size <= 10_000_000, key, "at most 1e7 points in all", size)


def _coincidence(s, c):
    """Distinct points, sorted; the model's step response must be non-zero at one of them,
    or no input moves the model there."""
    from ..model import step_response

    hs = s["coincidence"]
    if len(set(hs)) != len(hs):
        raise ConfigError("pfc_o.coincidence must not repeat a point")
    p = c["plant"]
    Ap, Bp, Cp = (np.asarray(x, np.float64) for x in (p.Ap, p.Bp, p.Cp))
    S, _ = step_response(Ap, Bp.reshape(-1, 1), Cp.reshape(1, -1), hs, xp=np)
    if np.max(np.abs(S)) <= 1e-12:
        raise ConfigError(f"pfc_o.coincidence: the model's step response is zero at {list(hs)} samples "
                          "(its relative degree); choose later points")
    s["coincidence"] = tuple(sorted(hs))


def _physics_consistent(s, c):
    sec = "physics_plant"
    _check(s["rod_mm"] < s["bore_mm"], f"{sec}.rod_mm", f"< {sec}.bore_mm ({_fmt(s['bore_mm'])})", s["rod_mm"])
    _check(s["valve_delay_ms"] < s["pwm_period_ms"], f"{sec}.valve_delay_ms",
           f"< {sec}.pwm_period_ms ({_fmt(s['pwm_period_ms'])})", s["valve_delay_ms"])
    _check(s["static_N"] >= s["coulomb_N"], f"{sec}.static_N", f">= {sec}.coulomb_N ({_fmt(s['coulomb_N'])})",
           s["static_N"])
    if s.get("valve", "averaged") == "switching":  # each sample starts a PWM period (the paper's 10 ms)
        Ts_ms = 1e3 * c["plant"].Ts
        _check(abs(s["pwm_period_ms"] - Ts_ms) <= 1e-9 * Ts_ms, f"{sec}.pwm_period_ms",
               f"= plant.Ts ({_fmt(Ts_ms)} ms) with valve = 'switching'", s["pwm_period_ms"])
    stroke = c["plant"].stroke_mm
    _check(s["initial_position_mm"] <= stroke, f"{sec}.initial_position_mm",
           f"inside the stroke [0, {_fmt(stroke)}] mm", s["initial_position_mm"])


def _safety_ranges(s, c):
    y_lo, y_hi, r_lo, r_hi = safety_ranges(SafetyConfig(**s), c["plant"].stroke_mm)
    _check(y_lo < y_hi, "safety.y_min_mm", f"< safety.y_max_mm ({_fmt(y_hi)})", y_lo)
    _check(r_lo < r_hi, "safety.r_min_mm", f"< safety.r_max_mm ({_fmt(r_hi)})", r_lo)
    _check(y_lo <= r_lo and r_hi <= y_hi, "safety.r_min_mm",
           f"and safety.r_max_mm inside the valid measurement range [{_fmt(y_lo)}, {_fmt(y_hi)}] mm", [r_lo, r_hi])
    start = c["experiment"].start_mm
    for i, (_, r) in enumerate(c["experiment"].profile):
        _check(r_lo <= r <= r_hi, f"experiment.profile[{i}]",
               f"r_mm inside the reference range [{_fmt(r_lo)}, {_fmt(r_hi)}] mm (safety.r_min_mm, safety.r_max_mm)", r)
    for i, d in enumerate(c["experiment"].distances_mm):
        _check(r_lo <= start + d <= r_hi, f"experiment.distances_mm[{i}]",
               f"with start_mm ({_fmt(start)}) inside the reference range [{_fmt(r_lo)}, {_fmt(r_hi)}] mm "
               "(safety.r_min_mm, safety.r_max_mm)" if start else
               f"inside the reference range [{_fmt(r_lo)}, {_fmt(r_hi)}] mm (safety.r_min_mm, safety.r_max_mm)", d)


def _anti_hunting(s, c):
    """A dead band's width, or a compensation amplitude, without its switch does nothing: refuse it."""
    if s["deadband"] == "off" and s["deadband_mm"] != 0.0:
        raise ConfigError(f"anti_hunting.deadband_mm is {_fmt(s['deadband_mm'])} but anti_hunting.deadband = 'off' "
                          "(set deadband = 'hold' or 'freeze', or leave deadband_mm out)")
    if not s["friction_comp"] and s["u_comp_pwm"] != 0.0:
        raise ConfigError(f"anti_hunting.u_comp_pwm is {_fmt(s['u_comp_pwm'])} but anti_hunting.friction_comp = false "
                          "(set friction_comp = true, or leave u_comp_pwm out)")


# Shapes that join fields, checked before the fields' own rules.
SHAPE_RULES = {
    "plant": (_plant_order,),
    "observer": (_poles_per_state("observer", "poles", lambda c: c["plant"].n + 1, "augmented state"),),
    "pfc_o": (_poles_per_state("pfc_o", "observer_poles", lambda c: c["plant"].n, "plant state"),),
}
# The other rules that join fields, checked after them (keyed by section or sub-table; a sub-table's
# rules get {"key": its dotted name} for the sections before it).
SECTION_RULES = {
    "plant": (_plant_rank,),
    "mpc": (_mpc_limits,),
    "observer": (_distinct("observer.poles", " (repeated poles make placement ill-conditioned)"),),
    "nonlinear_gain": (_gain_finite,),
    "experiment": (_experiment_fits,),
    "tuning": (_seeds_differ, _batch_friction),
    "tuning.grid": (_grid_size,),
    "pfc_o": (_coincidence, _distinct("pfc_o.observer_poles")),
    "physics_plant": (_physics_consistent,),
    "safety": (_safety_ranges,),
    "anti_hunting": (_anti_hunting,),
}


def _families_fit_plant(cfg: Config) -> None:
    """A perturbation family that does not act on the simulated plant must stay at its nominal value."""
    kind = cfg.plant.kind
    for name in PHYSICS_ONLY_FAMILIES if kind == "arx" else LINEAR_ONLY_FAMILIES:
        dist = cfg.perturbations.get(name)
        if not (dist.is_fixed and dist.value == nominal(name)):
            need = "physics" if kind == "arx" else "arx"
            raise ConfigError(f"perturbations.{name} acts on the {need} plant only; with plant.kind = "
                              f"{kind!r} leave it out")


def _horizons(cfg: Config) -> None:
    """The delay against the experiment, the plant's powers against Np."""
    delay = cfg.perturbations.get("delay")
    longest = int(delay.support_max())
    steps = [("experiment.duration_s", cfg.steps)]
    if cfg.tuning.duration_s is not None:
        steps.append(("tuning.duration_s", int(round(cfg.tuning.duration_s / cfg.plant.Ts))))
    field = "perturbations.delay" + {"fixed": "", "uniform": ".high", "choice": ".values"}[delay.dist]
    _check(longest <= DELAY_MAX, field, f"<= {DELAY_MAX} samples (the delay line is unrolled in the rollout)", longest)
    for name, n in steps:
        _check(longest < n, field, f"< the {n} samples of the experiment ({name})", longest)
    rho = spectral_radius(cfg.plant)
    if rho > 1.0 and cfg.mpc.Np * math.log10(rho) > 300:
        raise ConfigError(f"mpc.Np must be <= {int(300 / math.log10(rho))} for this plant: its largest pole "
                          f"|p| = {rho:.6g} grows by |p|^Np, beyond float64 over {cfg.mpc.Np} samples")


def tuning_horizon(cfg: Config) -> None:
    """The tuning batch's horizon must fit the experiment: checked by the tuner (tuning.problem), not at load, so
    that a config with a long tuning horizon still simulates a shorter experiment."""
    if cfg.tuning.duration_s is not None and cfg.tuning.duration_s > cfg.experiment.duration_s:
        raise ConfigError(f"tuning.duration_s must be <= experiment.duration_s ({_fmt(cfg.experiment.duration_s)} s), "
                          f"got {_fmt(cfg.tuning.duration_s)}")


def _rate_feasible(cfg: Config) -> None:
    """Amplitude and rate limits must be jointly feasible from every reachable u(k-1).

    If ``du_min <= 0 <= du_max`` then ``du = 0`` (``eta = 0``) satisfies both
    sets of limits from any ``u(k-1)`` in ``[u_min, u_max]``, so the QP is always
    feasible. If the rate window excludes 0, the input must keep moving, and
    from ``u(k-1) = u_max`` (or ``u_min``) no admissible move exists: reject it.
    """
    lo, hi = cfg.mpc.du_min, cfg.mpc.du_max
    if lo is not None and lo > 0:
        raise ConfigError(f"mpc.du_min must be <= 0, got {_fmt(lo)}: with u(k-1) = mpc.u_max ({_fmt(cfg.mpc.u_max)}) "
                          "no input satisfies both the rate and the amplitude limits (infeasible)")
    if hi is not None and hi < 0:
        raise ConfigError(f"mpc.du_max must be >= 0, got {_fmt(hi)}: with u(k-1) = mpc.u_min ({_fmt(cfg.mpc.u_min)}) "
                          "no input satisfies both the rate and the amplitude limits (infeasible)")


def tuned_options(cfg: Config) -> None:
    """The tuner may move an anti-hunting option only where it is switched on: checked by the tuner
    (tuning.problem), not at load, so that a config that tunes them still runs with a switch turned off."""
    ah = cfg.anti_hunting
    for name, on, switch in (("deadband_mm", ah.deadband != "off", "anti_hunting.deadband = 'hold' or 'freeze'"),
                             ("u_comp_pwm", ah.friction_comp, "anti_hunting.friction_comp = true")):
        if name in cfg.tuning.tuned and not on:
            raise ConfigError(f"tuning.tuned includes {name!r}, which does nothing unless {switch}")
        lo, hi = getattr(cfg.tuning, name)
        if name in cfg.tuning.tuned:
            _check(lo < hi, f"tuning.{name}", "a [low, high] pair with low < high", [lo, hi])


CONFIG_RULES = (_families_fit_plant, _horizons, _rate_feasible)


def spectral_radius(plant: PlantConfig) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(np.asarray(plant.Ap, np.float64)))))


