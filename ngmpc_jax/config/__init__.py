"""Configuration: one schema, one validating walker, one TOML reader, one way to edit.

A config file has the sections of the paper's Table 1
(``shared/reference/paper-table1-parameters.toml``)::

    [plant]            Ap (n x n), Bp (n), Cp (n), Ts [s], supply_pressure_MPa, stroke_mm, kind
    [mpc]              Np, N, alpha, R, u_min, u_max [PWM counts], n_constrained,
                       du_min, du_max [PWM counts per sample, optional], qp_iterations
    [observer]         poles (n + 1 real numbers inside the unit disk)
    [nonlinear_gain]   k, e_max [mm]
    [experiment]       distances_mm, duration_s, settling_band, dtype
    [perturbations]    optional: one distribution per family of :mod:`ngmpc_jax.perturbations`
                       (a number, or {dist = "fixed" | "uniform" | "normal" | "lognormal" | "choice", ...}),
                       pwm_quantise, end_stops
    [montecarlo]       optional: overshoot_limit_pct, hunting_limit_mm, chunk_size, envelope_scenarios, dtype
    [physics_plant]    optional: the physics model of the rig, simulated when plant.kind = "physics"
    [pi]               optional: kp, ki, anti_windup ("clamping" | "back-calculation"), kaw (the PI baseline)
    [pfc_o]            optional: clrt_s, coincidence (samples), observer_poles (n) (the PFC-O baseline)
    [safety]           optional: y_min_mm, y_max_mm, r_min_mm, r_max_mm (default: from the stroke)
    [anti_hunting]     optional (default off): deadband ("off" | "hold" | "freeze"), deadband_mm,
                       friction_comp, u_comp_pwm, and the gradient tuners' smoothing widths (issue 17)
    [tuning]           optional: what ``ngmpc tune`` and ``ngmpc grid`` tune, within which bounds,
                       with which optimiser, objective and margins; sub-tables
                       [tuning.weights] and [tuning.grid] (see :class:`TuningConfig`)

Units everywhere: position y in mm, valve command u in 8-bit PWM counts
(+255 extends through valve 1, -255 retracts through valve 2), time in s.

* :mod:`.schema`: the frozen dataclasses; each field declared once, with its default, rule,
  unit and meaning; the perturbation families with their nominal values;
* :mod:`.parse`: :func:`parse_config`, the walker over the schema and the rules that join fields;
* :mod:`.toml_io`: :func:`load_config`, :func:`apply_overrides`, :func:`config_to_dict`,
  :func:`config_to_toml` and :func:`replace` (edit by dotted keys, validated again).

Every value is validated in :mod:`.parse` and nowhere else. A bad value raises
:class:`ConfigError` whose message names the field as ``section.key`` and the
allowed range, e.g. ``mpc.R must be > 0, got -1``; the CLI prints that one line
and exits with code 2.
"""

from .parse import check_fields, parse_config, plant_warnings
from .schema import (CONFIG_MAX_BYTES, DELAY_MAX, DISTANCES_MAX, DISTRIBUTIONS, LINEAR_ONLY_FAMILIES,
                     MPC_MAX_CONSTRAINED, MPC_MAX_N, MPC_MAX_NP, PERTURBATION_FAMILIES, PHYSICS_ONLY_FAMILIES,
                     PLANT_MAX_ABS, PLANT_MAX_ORDER, PWM_MAX, SECTIONS, TUNABLE, TUNABLE_ALL, AntiHuntingConfig, Config, ConfigError, Distribution, ExperimentConfig, GridAxis,
                     GridConfig, MonteCarloConfig, MPCConfig, NonlinearGainConfig, ObserverConfig, PerturbationsConfig,
                     PFCOConfig, PhysicsPlantConfig, PIConfig, PlantConfig, SafetyConfig, TuningConfig, TuningWeights,
                     default_of, meta, nominal, view)
from .toml_io import apply_overrides, config_to_dict, config_to_toml, load_config, replace
from .toml_text import compact_toml, config_like_source

__all__ = [
    "ConfigError",
    "Distribution",
    "PerturbationsConfig",
    "MonteCarloConfig",
    "TuningConfig",
    "TuningWeights",
    "PIConfig",
    "PFCOConfig",
    "PhysicsPlantConfig",
    "SafetyConfig",
    "GridConfig",
    "GridAxis",
    "TUNABLE",
    "TUNABLE_ALL",
    "AntiHuntingConfig",
    "PERTURBATION_FAMILIES",
    "PlantConfig",
    "MPCConfig",
    "ObserverConfig",
    "NonlinearGainConfig",
    "ExperimentConfig",
    "Config",
    "load_config",
    "parse_config",
    "apply_overrides",
    "config_to_dict",
    "plant_warnings",
    # added with the package
    "config_to_toml",
    "config_like_source",
    "compact_toml",
    "replace",
    "nominal",
    "meta",
    "view",
    "default_of",
    "check_fields",
    "SECTIONS",
    "DISTRIBUTIONS",
    "LINEAR_ONLY_FAMILIES",
    "PHYSICS_ONLY_FAMILIES",
    "PLANT_MAX_ORDER",
    "PLANT_MAX_ABS",
    "MPC_MAX_NP",
    "MPC_MAX_N",
    "MPC_MAX_CONSTRAINED",
    "PWM_MAX",
    "DELAY_MAX",
    "DISTANCES_MAX",
    "CONFIG_MAX_BYTES",
]
