"""Configuration: one TOML parser, one place for units, defaults and validation.

A config file has the sections of the paper's Table 1
(``shared/reference/paper-table1-parameters.toml``)::

    [plant]            Ap (n x n), Bp (n), Cp (n), Ts [s], supply_pressure_MPa, stroke_mm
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
    [tuning]           optional: what ``ngmpc tune`` and ``ngmpc grid`` tune, within which bounds,
                       with which optimiser, objective and margins; sub-tables
                       [tuning.weights] and [tuning.grid] (see :class:`TuningConfig`)

Units everywhere: position y in mm, valve command u in 8-bit PWM counts
(+255 extends through valve 1, -255 retracts through valve 2), time in s.

Every value is validated here and nowhere else. A bad value raises
:class:`ConfigError` whose message names the field as ``section.key`` and the
allowed range, e.g. ``mpc.R must be > 0, got -1``; the CLI prints that one line
and exits with code 2.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from .limits import MIN_KNL_MARGIN, MIN_SPECTRAL_RADIUS_MARGIN, PWM_LIMIT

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
]

# Upper bounds, each with its reason (a config past them would run out of memory or for hours).
PLANT_MAX_ORDER = 20         # ARX models of this rig are order 3; the rank tests raise A to the power n + 1
PLANT_MAX_ABS = 1e6          # |entries| of Ap, Bp, Cp: the observability matrix holds C A^(n+1), which must
#                              stay finite (1e6-scale entries of a 20-state model stay below 1e150)
MPC_MAX_NP = 1000            # the design scans Np prediction steps and the plant's powers A^Np must stay finite
MPC_MAX_N = 20               # Laguerre terms: eta has N entries; the QP's vertex has N active rows (the paper: 3)
MPC_MAX_CONSTRAINED = 50     # QP rows (2 m - 1 with rate limits); the in-loop QP runs 3 (rows + N) iterations
PWM_MAX = PWM_LIMIT            # the valves are driven by an 8-bit PWM: |u| <= 255 counts (ngmpc_jax.limits)
DELAY_MAX = 100              # perturbations.delay, samples: the delay line is unrolled in the rollout (compile
#                              time grows ~0.2 s per sample); 100 samples is 1 s at Ts = 10 ms, 50x the paper's 2
DISTANCES_MAX = 1000         # experiment.distances_mm: every distance multiplies every batch
CONFIG_MAX_BYTES = 16 * 2**20  # a config is a few kB; refuse to read /dev/zero or a stray archive


class ConfigError(ValueError):
    """A configuration value is missing, malformed or out of range.

    The message is one line that names the field (``section.key``).
    """


# --------------------------------------------------------------------------
# Typed, frozen configuration objects. Matrices are stored as tuples so the
# objects are hashable (they are used as static arguments of jitted functions).
# --------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class PlantConfig:
    Ap: tuple[tuple[float, ...], ...]
    Bp: tuple[float, ...]
    Cp: tuple[float, ...]
    Ts: float = 0.01
    supply_pressure_MPa: float = 0.6
    stroke_mm: float = 200.0
    kind: str = "arx"   # the simulated plant: "arx" (Ap, Bp, Cp) or "physics" ([physics_plant])

    @property
    def n(self) -> int:
        return len(self.Ap)


@dataclasses.dataclass(frozen=True)
class MPCConfig:
    Np: int = 20
    N: int = 3
    alpha: float = 0.1
    R: float = 0.1
    u_min: float = -255.0
    u_max: float = 255.0
    n_constrained: int = 1
    du_min: float | None = None
    du_max: float | None = None
    qp_iterations: int = 0  # 0: automatic (enough for exact termination)


@dataclasses.dataclass(frozen=True)
class ObserverConfig:
    poles: tuple[float, ...]


@dataclasses.dataclass(frozen=True)
class NonlinearGainConfig:
    k: float = 12.0
    e_max: float = 0.1


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    distances_mm: tuple[float, ...] = (50.0, 100.0, 150.0)
    duration_s: float = 20.0
    settling_band: float = 0.02
    dtype: str = "float64"


@dataclasses.dataclass(frozen=True)
class Distribution:
    """A scalar distribution: ``fixed`` (value), ``uniform`` (low, high), ``normal`` (mean, std),
    ``lognormal`` (mean, sigma of the logarithm), ``choice`` (values, p)."""

    dist: str = "fixed"
    value: float = 0.0
    low: float = 0.0
    high: float = 0.0
    mean: float = 0.0
    std: float = 0.0
    sigma: float = 0.0
    values: tuple[float, ...] = ()
    p: tuple[float, ...] = ()

    @property
    def is_fixed(self) -> bool:
        return self.dist == "fixed"

    def support_max(self) -> float:
        """Largest value a draw can take (inf for unbounded distributions)."""
        if self.dist == "fixed":
            return self.value
        if self.dist == "uniform":
            return self.high
        if self.dist == "choice":
            return max(self.values)
        return math.inf


# Family -> (nominal value, lower bound of its parameters, integer?, meaning)
PERTURBATION_FAMILIES = {
    "gain": (1.0, 0.0, False, "multiplicative drive gain (payload, supply pressure)"),
    "gain_extend": (1.0, 0.0, False, "extra gain factor for u > 0"),
    "gain_retract": (1.0, 0.0, False, "extra gain factor for u < 0"),
    "pole_shift": (0.0, -math.inf, False, "additive shift of each plant pole"),
    "deadzone_extend": (0.0, 0.0, False, "valve dead-zone for u > 0, PWM counts"),
    "deadzone_retract": (0.0, 0.0, False, "valve dead-zone for u < 0, PWM counts"),
    "delay": (0, 0, True, "transport delay, samples"),
    "stiction": (0.0, 0.0, False, "drive below which the rod holds, PWM counts"),
    "coulomb": (0.0, 0.0, False, "Coulomb friction loss, PWM counts"),
    "encoder_mm": (0.0, 0.0, False, "encoder resolution, mm (0: none)"),
    "noise_std_mm": (0.0, 0.0, False, "measurement noise standard deviation, mm"),
    # Families of the physics plant (plant.kind = "physics"); appended, so the streams above keep their seeds.
    "payload_kg": (0.0, 0.0, False, "payload on the rod, kg (physics plant)"),
    "supply_scale": (1.0, 0.0, False, "factor on the gauge supply pressure (physics plant)"),
    "friction_scale": (1.0, 0.0, False, "factor on every friction force (physics plant)"),
    "conductance_scale": (1.0, 0.0, False, "factor on both valves' sonic conductance (physics plant)"),
}
# Families that act only on one kind of plant (the others, delay, encoder and noise, act on both).
LINEAR_ONLY_FAMILIES = ("gain", "gain_extend", "gain_retract", "pole_shift", "deadzone_extend", "deadzone_retract",
                        "stiction", "coulomb")
PHYSICS_ONLY_FAMILIES = ("payload_kg", "supply_scale", "friction_scale", "conductance_scale")


@dataclasses.dataclass(frozen=True)
class PerturbationsConfig:
    families: tuple[tuple[str, Distribution], ...] = ()
    pwm_quantise: bool = False
    end_stops: bool = False

    def get(self, name: str) -> Distribution:
        for k, v in self.families:
            if k == name:
                return v
        return Distribution("fixed", value=float(PERTURBATION_FAMILIES[name][0]))


@dataclasses.dataclass(frozen=True)
class PhysicsPlantConfig:
    """The physics model of the rig (:mod:`ngmpc_jax.physics`), used when ``plant.kind = "physics"``.

    Stroke, supply pressure (gauge) and ``Ts`` come from ``[plant]``. The defaults are this
    rig's (paper, section 2), calibrated as docs/physics-plant.md describes; each is argued
    in configs/physics.toml.
    """

    bore_mm: float = 40.0                   # ISO 15552 pairs the paper's 16 mm rod with a 40 mm bore
    rod_mm: float = 16.0                    # the paper's rod diameter
    dead_volume_1_cm3: float = 5.0          # ports, cushion and the valve's outlet: valves sit on the cylinder ends
    dead_volume_2_cm3: float = 5.0
    moving_mass_kg: float = 1.01            # piston, 16 mm steel rod and the encoder's laser-stripe fixture (calibrated)
    atmosphere_kPa: float = 101.325
    temperature_K: float = 293.15           # supply and chamber air at room temperature
    kappa: float = 1.2                      # polytropic exponent, between isothermal (1) and adiabatic (1.4)
    conductance_dm3_s_bar: float = 0.0414   # ISO 6358 sonic conductance C of each valve path (calibrated)
    critical_ratio: float = 0.35            # ISO 6358 b of a small poppet solenoid valve
    valve_delay_ms: float = 1.63            # opening delay: shorter PWM pulses do not open the valve (calibrated)
    pwm_period_ms: float = 10.0             # one PWM period per control sample
    coulomb_N: float = 5.8                  # seal friction, under 1 % of the 754 N a 40 mm bore makes (calibrated)
    static_N: float = 6.82                  # breakaway force (calibrated)
    stribeck_velocity_mm_s: float = 10.0
    viscous_N_s_m: float = 24.6             # (calibrated)
    friction: str = "exact"                 # "exact" stick/slip, or "smooth" (tanh; for gradients)
    smooth_velocity_mm_s: float = 10.0      # tanh width of the smooth friction (6 % of full speed)
    substeps: int = 10                      # integrator steps per sample (1 ms)
    initial_position_mm: float = 0.0        # the experiments start fully retracted


@dataclasses.dataclass(frozen=True)
class MonteCarloConfig:
    overshoot_limit_pct: float = 10.0
    hunting_limit_mm: float = 0.5   # peak-to-peak of y over the last second above this: hunting
    chunk_size: int = 16384
    envelope_scenarios: int = 256
    dtype: str = "float32"


TUNABLE = ("k", "e_max", "R", "alpha", "poles")


@dataclasses.dataclass(frozen=True)
class PIConfig:
    """The PI baseline (the paper gives no gains; these are starting points, not the paper's)."""

    kp: float = 5.0                  # PWM counts per mm
    ki: float = 1.0                  # PWM counts per (mm s)
    anti_windup: str = "clamping"    # or "back-calculation"
    kaw: float = 1.0                 # back-calculation gain, 1/s


@dataclasses.dataclass(frozen=True)
class PFCOConfig:
    """The PFC-O baseline (the paper gives no parameters; starting points, not the paper's)."""

    clrt_s: float = 0.5                                # closed-loop response time, s
    coincidence: tuple[int, ...] = (10,)               # coincidence points, samples
    observer_poles: tuple[float, ...] = (0.5, 0.55, 0.6)  # internal-model observer, one per plant state


@dataclasses.dataclass(frozen=True)
class TuningWeights:
    """Weights of the tuning objective's terms (see :mod:`tuning.objective`)."""

    itae: float = 1.0
    overshoot: float = 0.1
    settling: float = 1.0
    effort: float = 0.0
    chatter: float = 0.01
    noise: float = 0.1
    stability: float = 10.0


@dataclasses.dataclass(frozen=True)
class GridAxis:
    """One grid axis: ``n`` points from ``low`` to ``high`` (``scale`` linear or log), or ``values``.

    For ``poles`` the value is the first (slowest-listed) observer pole; the others keep
    their spacing from ``observer.poles``.
    """

    name: str
    low: float | None = None
    high: float | None = None
    n: int | None = None
    scale: str = "linear"
    values: tuple[float, ...] | None = None

    def points(self) -> np.ndarray:
        if self.values is not None:
            return np.asarray(self.values, np.float64)
        if self.scale == "log":
            return np.geomspace(self.low, self.high, self.n)
        return np.linspace(self.low, self.high, self.n)


@dataclasses.dataclass(frozen=True)
class GridConfig:
    """``ngmpc grid``: a Cartesian product of the axes (``mode = "grid"``) or ``samples``
    uniform (log-uniform for ``scale = "log"``) draws inside their ranges (``mode = "random"``)."""

    mode: str = "grid"
    samples: int = 256
    seed: int = 0
    chunk_size: int = 64
    axes: tuple[GridAxis, ...] = (
        GridAxis("k", 2.0, 40.0, 13, "log"),
        GridAxis("e_max", 0.01, 1.0, 13, "log"),
    )


@dataclasses.dataclass(frozen=True)
class TuningConfig:
    """``ngmpc tune``: parameters, bounds, optimiser, objective, margins, scenario batch."""

    tuned: tuple[str, ...] = TUNABLE
    k: tuple[float, float] = (0.5, 40.0)
    e_max: tuple[float, float] = (0.01, 5.0)
    R: tuple[float, float] = (1e-3, 10.0)
    alpha: tuple[float, float] = (0.0, 0.9)
    poles: tuple[float, float] = (0.0, 0.95)
    optimizer: str = "adam"
    learning_rate: float = 0.15
    schedule: str = "cosine"
    steps: int = 150
    clip_norm: float = 1.0
    restarts: int = 4
    restart_spread: float = 1.0
    patience: int = 25
    rel_tol: float = 1e-4
    gradient: str = "auto"
    n_plants: int = 32
    seed: int = 1
    holdout_seed: int = 1000
    holdout_n: int = 1000
    dtype: str = "float64"
    checkpoint_every: int = 10
    duration_s: float | None = None   # horizon of the tuning batch (default: experiment.duration_s)
    aggregation: str = "cvar"
    cvar_beta: float = 0.8
    smooth_max_tau: float = 0.1
    spectral_radius_margin: float = 0.02
    knl_margin: float = 0.2
    weights: TuningWeights = TuningWeights()
    grid: GridConfig = GridConfig()


@dataclasses.dataclass(frozen=True)
class SafetyConfig:
    """What the controller accepts (:mod:`ngmpc_jax.controller`), mm. ``None``: from the stroke.

    A measurement outside ``[y_min_mm, y_max_mm]`` (default: one stroke beyond either end,
    which no encoder on the rod can report) is a sensor fault: the valves shut and the
    observer runs on its model until good samples return. A reference outside
    ``[r_min_mm, r_max_mm]`` (default: the stroke) is clamped to it.
    """

    y_min_mm: float | None = None
    y_max_mm: float | None = None
    r_min_mm: float | None = None
    r_max_mm: float | None = None


@dataclasses.dataclass(frozen=True)
class Config:
    plant: PlantConfig
    mpc: MPCConfig
    observer: ObserverConfig
    nonlinear_gain: NonlinearGainConfig
    experiment: ExperimentConfig
    perturbations: PerturbationsConfig = PerturbationsConfig()
    montecarlo: MonteCarloConfig = MonteCarloConfig()
    tuning: TuningConfig = TuningConfig()
    pi: PIConfig = PIConfig()
    pfc_o: PFCOConfig = PFCOConfig()
    physics_plant: PhysicsPlantConfig = PhysicsPlantConfig()
    safety: SafetyConfig = SafetyConfig()
    source: str = "<dict>"

    def safety_ranges(self) -> tuple[float, float, float, float]:
        """``(y_min, y_max, r_min, r_max)`` in mm, the defaults filled in from ``plant.stroke_mm``."""
        s, stroke = self.safety, self.plant.stroke_mm
        pick = lambda v, d: d if v is None else v  # noqa: E731
        return (pick(s.y_min_mm, -stroke), pick(s.y_max_mm, 2.0 * stroke), pick(s.r_min_mm, 0.0),
                pick(s.r_max_mm, stroke))

    @property
    def steps(self) -> int:
        """Number of samples in one experiment, round(duration_s / Ts)."""
        return int(round(self.experiment.duration_s / self.plant.Ts))


_SECTIONS: dict[str, type] = {
    "plant": PlantConfig,
    "mpc": MPCConfig,
    "observer": ObserverConfig,
    "nonlinear_gain": NonlinearGainConfig,
    "experiment": ExperimentConfig,
    "perturbations": PerturbationsConfig,
    "montecarlo": MonteCarloConfig,
    "tuning": TuningConfig,
    "pi": PIConfig,
    "pfc_o": PFCOConfig,
    "physics_plant": PhysicsPlantConfig,
    "safety": SafetyConfig,
}
# Sections later issues add; accepted and kept verbatim so a config written for a
# newer feature still loads for the commands that do not use it.
_PASSTHROUGH_SECTIONS = frozenset()


# --------------------------------------------------------------------------
# Scalar and array checks. Each takes the field name for the message.
# --------------------------------------------------------------------------


def _fmt(v: Any) -> str:
    if isinstance(v, str):
        return repr(v)
    if isinstance(v, float) and v.is_integer() and abs(v) < 1e15:
        return str(int(v)) if not math.isnan(v) else "nan"
    return str(v)


def _number(field: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{field} must be a number, got {_fmt(v)}")
    v = float(v)
    if not math.isfinite(v):
        raise ConfigError(f"{field} must be finite, got {v}")
    return v


def _integer(field: str, v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{field} must be an integer, got {_fmt(v)}")
    if isinstance(v, float) and (not math.isfinite(v) or not v.is_integer()):
        raise ConfigError(f"{field} must be an integer, got {_fmt(v)}")
    return int(v)


def _vector(field: str, v: Any, length: int | None = None) -> tuple[float, ...]:
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        v = [v]
    if not isinstance(v, list):
        raise ConfigError(f"{field} must be a list of numbers, got {_fmt(v)}")
    # Accept a column written as [[a], [b], ...].
    if v and all(isinstance(row, list) and len(row) == 1 for row in v):
        v = [row[0] for row in v]
    out = tuple(_number(f"{field}[{i}]", x) for i, x in enumerate(v))
    if length is not None and len(out) != length:
        raise ConfigError(f"{field} must have {length} entries, got {len(out)}")
    return out


def _matrix(field: str, v: Any) -> tuple[tuple[float, ...], ...]:
    if not isinstance(v, list) or not v or not all(isinstance(r, list) for r in v):
        raise ConfigError(f"{field} must be a non-empty list of rows, got {_fmt(v)}")
    rows = tuple(_vector(f"{field}[{i}]", r) for i, r in enumerate(v))
    n = len(rows)
    for i, r in enumerate(rows):
        if len(r) != n:
            raise ConfigError(f"{field} must be square ({n} x {n}), row {i} has {len(r)} entries")
    return rows


def _check(cond: bool, field: str, rule: str, value: Any) -> None:
    if not cond:
        raise ConfigError(f"{field} must be {rule}, got {_fmt(value)}")


# --------------------------------------------------------------------------
# Parsing
# --------------------------------------------------------------------------


def _section(raw: dict, name: str, required: bool = True) -> dict:
    sec = raw.get(name)
    if sec is None:
        if required:
            raise ConfigError(f"{name}: section [{name}] is missing")
        return {}
    if not isinstance(sec, dict):
        raise ConfigError(f"{name} must be a table [{name}], got {_fmt(sec)}")
    cls = _SECTIONS[name]
    known = {f.name for f in dataclasses.fields(cls)}
    if cls is PerturbationsConfig:
        known = (known - {"families"}) | set(PERTURBATION_FAMILIES)
    for key in sec:
        if key not in known:
            raise ConfigError(
                f"{name}.{key} is not a known key (known: {', '.join(sorted(known))})"
            )
    return sec


def _require(sec: dict, section: str, key: str) -> Any:
    if key not in sec:
        raise ConfigError(f"{section}.{key} is missing")
    return sec[key]


def _parse_plant(raw: dict) -> PlantConfig:
    s = _section(raw, "plant")
    Ap = _matrix("plant.Ap", _require(s, "plant", "Ap"))
    n = len(Ap)
    if n > PLANT_MAX_ORDER:
        raise ConfigError(f"plant.Ap must be at most {PLANT_MAX_ORDER} x {PLANT_MAX_ORDER} (the model's order), "
                          f"got {n} x {n}")
    Bp = _vector("plant.Bp", _require(s, "plant", "Bp"))
    if len(Bp) != n:
        raise ConfigError(f"plant.Bp must have {n} entries to match plant.Ap ({n} x {n}), got {len(Bp)}")
    Cp = _vector("plant.Cp", _require(s, "plant", "Cp"))
    if len(Cp) != n:
        raise ConfigError(f"plant.Cp must have {n} entries to match plant.Ap ({n} x {n}), got {len(Cp)}")
    for name, v in (("Ap", [x for row in Ap for x in row]), ("Bp", Bp), ("Cp", Cp)):
        for i, x in enumerate(v):
            where = f"plant.{name}[{i // n}][{i % n}]" if name == "Ap" else f"plant.{name}[{i}]"
            _check(abs(x) <= PLANT_MAX_ABS, where, "in [-1e6, 1e6] (larger entries overflow the model's rank tests)", x)
    Ts = _number("plant.Ts", s.get("Ts", 0.01))
    _check(Ts > 0, "plant.Ts", "> 0 s", Ts)
    p = _number("plant.supply_pressure_MPa", s.get("supply_pressure_MPa", 0.6))
    _check(p > 0, "plant.supply_pressure_MPa", "> 0", p)
    stroke = _number("plant.stroke_mm", s.get("stroke_mm", 200.0))
    _check(stroke > 0, "plant.stroke_mm", "> 0 mm", stroke)
    kind = _choice("plant.kind", s.get("kind", "arx"), ("arx", "physics"))
    plant = PlantConfig(Ap=Ap, Bp=Bp, Cp=Cp, Ts=Ts, supply_pressure_MPa=p, stroke_mm=stroke, kind=kind)
    _check_model(plant)
    return plant


def _check_model(plant: PlantConfig) -> None:
    """Rank tests of the plant and of the augmented model (eqs. 4-9)."""
    # Imported here: model.py depends on nothing in this module.
    from . import model

    Ap, Bp, Cp = (np.asarray(x, dtype=float) for x in (plant.Ap, plant.Bp, plant.Cp))
    try:
        with np.errstate(over="raise", invalid="raise"):
            A, B, C = model.augment_np(Ap, Bp.reshape(-1, 1), Cp.reshape(1, -1))
            observable, controllable = model.is_observable_np(A, C), model.is_controllable_np(A, B)
    except (FloatingPointError, np.linalg.LinAlgError):
        raise ConfigError("plant: the augmented model's rank tests overflow; scale plant.Ap, plant.Bp and "
                          "plant.Cp") from None
    if not observable:
        raise ConfigError(
            "plant: the augmented model (eq. 9) is not observable from y, "
            "so no observer can be placed; check plant.Ap and plant.Cp"
        )
    if not controllable:
        raise ConfigError(
            "plant: the augmented model (eq. 9) is not controllable from du; "
            "check plant.Ap and plant.Bp (a zero at z = 1 cancels the integrator)"
        )


def _parse_mpc(raw: dict) -> MPCConfig:
    s = _section(raw, "mpc")
    d = MPCConfig()
    Np = _integer("mpc.Np", s.get("Np", d.Np))
    _check(1 <= Np <= MPC_MAX_NP, "mpc.Np", f"in [1, {MPC_MAX_NP}] (the design scans the horizon)", Np)
    N = _integer("mpc.N", s.get("N", d.N))
    _check(1 <= N <= MPC_MAX_N, "mpc.N", f"in [1, {MPC_MAX_N}] (Laguerre terms)", N)
    _check(Np >= N, "mpc.Np", f">= mpc.N ({N})", Np)
    alpha = _number("mpc.alpha", s.get("alpha", d.alpha))
    _check(0.0 <= alpha < 1.0, "mpc.alpha", "in [0, 1)", alpha)
    R = _number("mpc.R", s.get("R", d.R))
    _check(R > 0, "mpc.R", "> 0", R)
    u_min = _number("mpc.u_min", s.get("u_min", d.u_min))
    u_max = _number("mpc.u_max", s.get("u_max", d.u_max))
    for key, u in (("u_min", u_min), ("u_max", u_max)):
        _check(abs(u) <= PWM_MAX, f"mpc.{key}", "in [-255, 255] (the valves' PWM is 8-bit: |u| <= 255 counts)", u)
    _check(u_min < u_max, "mpc.u_min", f"< mpc.u_max ({_fmt(u_max)})", u_min)
    _check(u_min <= 0.0 <= u_max, "mpc.u_min", "<= 0 <= mpc.u_max (u = 0 holds the rod)", u_min)
    m = _integer("mpc.n_constrained", s.get("n_constrained", d.n_constrained))
    _check(1 <= m <= MPC_MAX_CONSTRAINED, "mpc.n_constrained",
           f"in [1, {MPC_MAX_CONSTRAINED}] (QP rows; the in-loop QP's cost grows with them)", m)
    _check(m <= Np, "mpc.n_constrained", f"<= mpc.Np ({Np}), the prediction horizon", m)
    du_min = s.get("du_min")
    du_max = s.get("du_max")
    du_min = None if du_min is None else _number("mpc.du_min", du_min)
    du_max = None if du_max is None else _number("mpc.du_max", du_max)
    for key, du in (("du_min", du_min), ("du_max", du_max)):
        if du is not None:
            _check(abs(du) <= 2 * PWM_MAX, f"mpc.{key}",
                   "in [-510, 510] PWM counts per sample (the widest move inside [-255, 255])", du)
    if du_min is not None and du_max is not None:
        _check(du_min < du_max, "mpc.du_min", f"< mpc.du_max ({_fmt(du_max)})", du_min)
    it = _integer("mpc.qp_iterations", s.get("qp_iterations", d.qp_iterations))
    _check(0 <= it <= 1000, "mpc.qp_iterations", "in [0, 1000] (0: automatic)", it)
    return MPCConfig(Np=Np, N=N, alpha=alpha, R=R, u_min=u_min, u_max=u_max,
                     n_constrained=m, du_min=du_min, du_max=du_max, qp_iterations=it)


def _parse_observer(raw: dict, n_aug: int) -> ObserverConfig:
    s = _section(raw, "observer")
    poles = _vector("observer.poles", _require(s, "observer", "poles"))
    if len(poles) != n_aug:
        raise ConfigError(
            f"observer.poles must have one pole per augmented state ({n_aug}), got {len(poles)}"
        )
    for i, p in enumerate(poles):
        _check(abs(p) < 1.0, f"observer.poles[{i}]", "inside the open unit disk (|p| < 1)", p)
    if len(set(poles)) != len(poles):
        raise ConfigError("observer.poles must be distinct (repeated poles make placement ill-conditioned)")
    return ObserverConfig(poles=poles)


def _parse_gain(raw: dict) -> NonlinearGainConfig:
    s = _section(raw, "nonlinear_gain")
    d = NonlinearGainConfig()
    k = _number("nonlinear_gain.k", s.get("k", d.k))
    _check(k >= 0, "nonlinear_gain.k", ">= 0 (k = 0 is CMPC)", k)
    e_max = _number("nonlinear_gain.e_max", s.get("e_max", d.e_max))
    _check(e_max > 0, "nonlinear_gain.e_max", "> 0 mm", e_max)
    _check(k * e_max <= 50.0, "nonlinear_gain.k", f"<= 50 / e_max ({_fmt(50.0 / e_max)}) so cosh(k e_max) stays finite", k)
    return NonlinearGainConfig(k=k, e_max=e_max)


def _parse_experiment(raw: dict, stroke_mm: float, Ts: float) -> ExperimentConfig:
    s = _section(raw, "experiment")
    d = ExperimentConfig()
    dist = _vector("experiment.distances_mm", s.get("distances_mm", list(d.distances_mm)))
    if not dist:
        raise ConfigError("experiment.distances_mm must not be empty")
    if len(dist) > DISTANCES_MAX:
        raise ConfigError(f"experiment.distances_mm must hold at most {DISTANCES_MAX} distances, got {len(dist)}")
    for i, x in enumerate(dist):
        _check(0.0 < x <= stroke_mm, f"experiment.distances_mm[{i}]", f"in (0, {_fmt(stroke_mm)}] mm (the stroke)", x)
    dur = _number("experiment.duration_s", s.get("duration_s", d.duration_s))
    _check(dur > 0, "experiment.duration_s", "> 0 s", dur)
    _check(dur / Ts >= 2, "experiment.duration_s", f">= 2 samples ({_fmt(2 * Ts)} s)", dur)
    _check(dur / Ts <= 10_000_000, "experiment.duration_s", f"<= 1e7 samples ({_fmt(1e7 * Ts)} s)", dur)
    band = _number("experiment.settling_band", s.get("settling_band", d.settling_band))
    _check(0 < band < 1, "experiment.settling_band", "in (0, 1)", band)
    dtype = s.get("dtype", d.dtype)
    _check(dtype in ("float32", "float64"), "experiment.dtype", "'float32' or 'float64'", dtype)
    return ExperimentConfig(distances_mm=dist, duration_s=dur, settling_band=band, dtype=dtype)


def _parse_distribution(field: str, v: Any, lower: float, integer: bool) -> Distribution:
    num = _integer if integer else _number

    def bounded(f: str, x: Any) -> float:
        x = num(f, x)
        _check(x >= lower, f, f">= {_fmt(lower)}", x)
        return float(x)

    if not isinstance(v, dict):
        return Distribution("fixed", value=bounded(field, v))
    kinds = {"fixed": {"value"}, "uniform": {"low", "high"}, "normal": {"mean", "std"},
             "lognormal": {"mean", "sigma"}, "choice": {"values", "p"}}
    kind = v.get("dist", "fixed")
    if kind not in kinds:
        raise ConfigError(f"{field}.dist must be one of {', '.join(kinds)}, got {_fmt(kind)}")
    for key in v:
        if key != "dist" and key not in kinds[kind]:
            raise ConfigError(f"{field}.{key} is not a parameter of a {kind} distribution "
                              f"(parameters: {', '.join(sorted(kinds[kind]))})")
    if integer and kind in ("normal", "lognormal"):
        raise ConfigError(f"{field}.dist must be fixed, uniform or choice for an integer family, got {kind!r}")
    if kind == "fixed":
        return Distribution("fixed", value=bounded(f"{field}.value", _require(v, field, "value")))
    if kind == "uniform":
        lo = bounded(f"{field}.low", _require(v, field, "low"))
        hi = bounded(f"{field}.high", _require(v, field, "high"))
        _check(lo <= hi, f"{field}.low", f"<= {field}.high ({_fmt(hi)})", lo)
        return Distribution("uniform", low=lo, high=hi)
    if kind == "normal":
        mean = _number(f"{field}.mean", _require(v, field, "mean"))
        std = _number(f"{field}.std", _require(v, field, "std"))
        _check(std >= 0, f"{field}.std", ">= 0", std)
        return Distribution("normal", mean=mean, std=std)
    if kind == "lognormal":
        mean = _number(f"{field}.mean", _require(v, field, "mean"))
        sigma = _number(f"{field}.sigma", _require(v, field, "sigma"))
        _check(sigma >= 0, f"{field}.sigma", ">= 0", sigma)
        _check(lower <= 0, f"{field}.dist", "a distribution whose draws respect the family's bounds", kind)
        return Distribution("lognormal", mean=mean, sigma=sigma)
    vals = _require(v, field, "values")
    if not isinstance(vals, list) or not vals:
        raise ConfigError(f"{field}.values must be a non-empty list, got {_fmt(vals)}")
    values = tuple(bounded(f"{field}.values[{i}]", x) for i, x in enumerate(vals))
    p = v.get("p")
    if p is None:
        probs = tuple(1.0 / len(values) for _ in values)
    else:
        probs = _vector(f"{field}.p", p, len(values))
        for i, x in enumerate(probs):
            _check(0.0 <= x <= 1.0, f"{field}.p[{i}]", "in [0, 1]", x)
        _check(abs(sum(probs) - 1.0) < 1e-9, f"{field}.p", "summing to 1", round(sum(probs), 12))
    return Distribution("choice", values=values, p=tuple(probs))


def _parse_perturbations(raw: dict) -> PerturbationsConfig:
    s = _section(raw, "perturbations", required=False)
    fams = []
    for name, (_, lower, integer, _) in PERTURBATION_FAMILIES.items():
        if name in s:
            fams.append((name, _parse_distribution(f"perturbations.{name}", s[name], lower, integer)))
    flags = {}
    for key in ("pwm_quantise", "end_stops"):
        v = s.get(key, False)
        if not isinstance(v, bool):
            raise ConfigError(f"perturbations.{key} must be true or false, got {_fmt(v)}")
        flags[key] = v
    return PerturbationsConfig(families=tuple(fams), **flags)


def _parse_montecarlo(raw: dict) -> MonteCarloConfig:
    s = _section(raw, "montecarlo", required=False)
    d = MonteCarloConfig()
    lim = _number("montecarlo.overshoot_limit_pct", s.get("overshoot_limit_pct", d.overshoot_limit_pct))
    _check(lim >= 0, "montecarlo.overshoot_limit_pct", ">= 0 %", lim)
    chunk = _integer("montecarlo.chunk_size", s.get("chunk_size", d.chunk_size))
    _check(chunk >= 1, "montecarlo.chunk_size", ">= 1", chunk)
    env = _integer("montecarlo.envelope_scenarios", s.get("envelope_scenarios", d.envelope_scenarios))
    _check(env >= 0, "montecarlo.envelope_scenarios", ">= 0", env)
    dtype = s.get("dtype", d.dtype)
    _check(dtype in ("float32", "float64"), "montecarlo.dtype", "'float32' or 'float64'", dtype)
    hunt = _number("montecarlo.hunting_limit_mm", s.get("hunting_limit_mm", d.hunting_limit_mm))
    _check(hunt > 0, "montecarlo.hunting_limit_mm", "> 0 mm", hunt)
    return MonteCarloConfig(overshoot_limit_pct=lim, hunting_limit_mm=hunt, chunk_size=chunk, envelope_scenarios=env,
                            dtype=dtype)


def _bounds(field: str, v: Any) -> tuple[float, float]:
    b = _vector(field, v)
    if len(b) != 2:
        raise ConfigError(f"{field} must be [low, high], got {_fmt(list(v)) if isinstance(v, list) else _fmt(v)}")
    _check(b[0] < b[1], field, "[low, high] with low < high", list(b))
    return b


def _choice(field: str, v: Any, allowed: tuple[str, ...]) -> str:
    _check(isinstance(v, str) and v in allowed, field, " or ".join(repr(a) for a in allowed), v)
    return v


def _known(sec: dict, field: str, known: set) -> None:
    for key in sec:
        if key not in known:
            raise ConfigError(f"{field}.{key} is not a known key (known: {', '.join(sorted(known))})")


def _parse_grid_axis(field: str, name: str, v: Any) -> GridAxis:
    if name not in TUNABLE:
        raise ConfigError(f"{field} is not a tunable parameter (tunable: {', '.join(TUNABLE)})")
    if isinstance(v, list):
        vals = _vector(field, v)
        if not vals:
            raise ConfigError(f"{field} must not be empty")
        return GridAxis(name, values=vals)
    if not isinstance(v, dict):
        raise ConfigError(f"{field} must be a list of values or {{low, high, n, scale}}, got {_fmt(v)}")
    _known(v, field, {"low", "high", "n", "scale"})
    for key in ("low", "high", "n"):
        if key not in v:
            raise ConfigError(f"{field}.{key} is missing")
    low, high = _number(f"{field}.low", v["low"]), _number(f"{field}.high", v["high"])
    _check(low < high, f"{field}.low", f"< {field}.high ({_fmt(high)})", low)
    n = _integer(f"{field}.n", v["n"])
    _check(2 <= n <= 10_000, f"{field}.n", "in [2, 10000]", n)
    scale = _choice(f"{field}.scale", v.get("scale", "linear"), ("linear", "log"))
    if scale == "log":
        _check(low > 0, f"{field}.low", "> 0 for scale = 'log'", low)
    return GridAxis(name, low, high, n, scale)


def _parse_grid(s: dict) -> GridConfig:
    d = GridConfig()
    if not isinstance(s, dict):
        raise ConfigError(f"tuning.grid must be a table [tuning.grid], got {_fmt(s)}")
    mode = _choice("tuning.grid.mode", s.get("mode", d.mode), ("grid", "random"))
    samples = _integer("tuning.grid.samples", s.get("samples", d.samples))
    _check(1 <= samples <= 10_000_000, "tuning.grid.samples", "in [1, 1e7]", samples)
    seed = _integer("tuning.grid.seed", s.get("seed", d.seed))
    _check(0 <= seed < 2**32, "tuning.grid.seed", "in [0, 2^32)", seed)
    chunk = _integer("tuning.grid.chunk_size", s.get("chunk_size", d.chunk_size))
    _check(chunk >= 1, "tuning.grid.chunk_size", ">= 1", chunk)
    names = [k for k in s if k not in ("mode", "samples", "seed", "chunk_size")]
    axes = tuple(_parse_grid_axis(f"tuning.grid.{k}", k, s[k]) for k in names) if names else d.axes
    if mode == "random":
        for a in axes:
            if a.values is not None:
                raise ConfigError(f"tuning.grid.{a.name} must be {{low, high, n, scale}} in mode = 'random' "
                                  "(random samples are drawn inside [low, high])")
    else:
        size = int(np.prod([a.points().size for a in axes]))
        _check(size <= 10_000_000, "tuning.grid", "at most 1e7 points in all", size)
    return GridConfig(mode=mode, samples=samples, seed=seed, chunk_size=chunk, axes=axes)


def _parse_tuning(raw: dict) -> TuningConfig:
    s = _section(raw, "tuning", required=False)
    d = TuningConfig()
    kw: dict[str, Any] = {}
    tuned = s.get("tuned", list(d.tuned))
    if isinstance(tuned, str):
        tuned = [tuned]
    if not isinstance(tuned, list) or not tuned:
        raise ConfigError(f"tuning.tuned must be a non-empty list of parameter names, got {_fmt(tuned)}")
    for name in tuned:
        if name not in TUNABLE:
            raise ConfigError(f"tuning.tuned: {_fmt(name)} is not tunable (tunable: {', '.join(TUNABLE)})")
    if len(set(tuned)) != len(tuned):
        raise ConfigError("tuning.tuned must not repeat a parameter")
    kw["tuned"] = tuple(n for n in TUNABLE if n in tuned)
    for name in ("k", "e_max", "R"):
        b = _bounds(f"tuning.{name}", s.get(name, list(getattr(d, name))))
        _check(b[0] > 0, f"tuning.{name}", "[low, high] with low > 0 (log-scaled)", list(b))
        kw[name] = b
    b = _bounds("tuning.alpha", s.get("alpha", list(d.alpha)))
    _check(0 <= b[0] and b[1] < 1, "tuning.alpha", "[low, high] inside [0, 1)", list(b))
    kw["alpha"] = b
    b = _bounds("tuning.poles", s.get("poles", list(d.poles)))
    _check(-1 < b[0] and b[1] < 1, "tuning.poles", "[low, high] inside (-1, 1)", list(b))
    kw["poles"] = b
    kw["optimizer"] = _choice("tuning.optimizer", s.get("optimizer", d.optimizer), ("adam", "sgd"))
    kw["schedule"] = _choice("tuning.schedule", s.get("schedule", d.schedule), ("constant", "cosine", "exponential"))
    kw["gradient"] = _choice("tuning.gradient", s.get("gradient", d.gradient), ("auto", "forward", "reverse"))
    kw["aggregation"] = _choice("tuning.aggregation", s.get("aggregation", d.aggregation), ("mean", "cvar", "smooth_max"))
    kw["dtype"] = _choice("tuning.dtype", s.get("dtype", d.dtype), ("float32", "float64"))
    for name, rule, ok in (
        ("learning_rate", "> 0", lambda x: x > 0),
        ("clip_norm", "> 0", lambda x: x > 0),
        ("restart_spread", ">= 0", lambda x: x >= 0),
        ("rel_tol", ">= 0", lambda x: x >= 0),
        ("cvar_beta", "in (0, 1)", lambda x: 0 < x < 1),
        ("smooth_max_tau", "> 0", lambda x: x > 0),
        ("spectral_radius_margin", f"in [{MIN_SPECTRAL_RADIUS_MARGIN:g}, 1) (the certification floor; "
         "ngmpc verify refuses less)", lambda x: MIN_SPECTRAL_RADIUS_MARGIN <= x < 1),
        ("knl_margin", f"in [{MIN_KNL_MARGIN:g}, 10] (the certification floor; ngmpc verify refuses less)",
         lambda x: MIN_KNL_MARGIN <= x <= 10),
    ):
        x = _number(f"tuning.{name}", s.get(name, getattr(d, name)))
        _check(ok(x), f"tuning.{name}", rule, x)
        kw[name] = x
    for name, lo, hi in (("steps", 1, 100_000), ("restarts", 1, 1024), ("patience", 1, 100_000),
                         ("n_plants", 0, 1_000_000), ("holdout_n", 1, 10_000_000),
                         ("seed", 0, 2**32 - 1), ("holdout_seed", 0, 2**32 - 1), ("checkpoint_every", 0, 100_000)):
        x = _integer(f"tuning.{name}", s.get(name, getattr(d, name)))
        _check(lo <= x <= hi, f"tuning.{name}", f"in [{lo}, {hi}]", x)
        kw[name] = x
    if kw["holdout_seed"] == kw["seed"]:
        raise ConfigError(f"tuning.holdout_seed must differ from tuning.seed ({kw['seed']}): "
                          "the held-out Monte Carlo must use draws the tuner never saw")
    w = s.get("weights", {})
    if not isinstance(w, dict):
        raise ConfigError(f"tuning.weights must be a table [tuning.weights], got {_fmt(w)}")
    wd = TuningWeights()
    _known(w, "tuning.weights", {f.name for f in dataclasses.fields(TuningWeights)})
    wkw = {}
    for f in dataclasses.fields(TuningWeights):
        x = _number(f"tuning.weights.{f.name}", w.get(f.name, getattr(wd, f.name)))
        _check(x >= 0, f"tuning.weights.{f.name}", ">= 0", x)
        wkw[f.name] = x
    kw["weights"] = TuningWeights(**wkw)
    kw["grid"] = _parse_grid(s.get("grid", {}))
    if "duration_s" in s:
        dur = _number("tuning.duration_s", s["duration_s"])
        _check(dur >= 1.0, "tuning.duration_s", ">= 1 s (the steady-state window is the last second)", dur)
        kw["duration_s"] = dur
    return TuningConfig(**kw)


def _parse_pi(raw: dict) -> PIConfig:
    s = _section(raw, "pi", required=False)
    d = PIConfig()
    kw = {}
    for key in ("kp", "ki", "kaw"):
        v = _number(f"pi.{key}", s.get(key, getattr(d, key)))
        _check(v >= 0, f"pi.{key}", ">= 0", v)
        kw[key] = v
    kw["anti_windup"] = _choice("pi.anti_windup", s.get("anti_windup", d.anti_windup), ("clamping", "back-calculation"))
    return PIConfig(**kw)


def _parse_pfc_o(raw: dict, plant: PlantConfig) -> PFCOConfig:
    s = _section(raw, "pfc_o", required=False)
    d = PFCOConfig()
    clrt = _number("pfc_o.clrt_s", s.get("clrt_s", d.clrt_s))
    _check(clrt > 0, "pfc_o.clrt_s", "> 0 s", clrt)
    h = s.get("coincidence", list(d.coincidence))
    h = [h] if isinstance(h, int) and not isinstance(h, bool) else h
    if not isinstance(h, list) or not h:
        raise ConfigError(f"pfc_o.coincidence must be a non-empty list of samples, got {_fmt(h)}")
    hs = tuple(_integer(f"pfc_o.coincidence[{i}]", x) for i, x in enumerate(h))
    for i, x in enumerate(hs):
        _check(1 <= x <= 200, f"pfc_o.coincidence[{i}]", "in [1, 200] samples (the design unrolls the horizon)", x)
    if len(set(hs)) != len(hs):
        raise ConfigError("pfc_o.coincidence must not repeat a point")
    # The step response must be non-zero at some coincidence point, or no input moves the model there.
    Ap, Bp, Cp = (np.asarray(x, np.float64) for x in (plant.Ap, plant.Bp, plant.Cp))
    step, M, S = 0.0, np.eye(len(Ap)), []
    for k in range(1, max(hs) + 1):
        step = step + Cp @ M @ Bp
        M = Ap @ M
        if k in hs:
            S.append(step)
    if max(abs(x) for x in S) <= 1e-12:
        raise ConfigError(f"pfc_o.coincidence: the model's step response is zero at {list(hs)} samples "
                          "(its relative degree); choose later points")
    n = len(plant.Ap)
    poles = _vector("pfc_o.observer_poles", s.get("observer_poles", list(d.observer_poles)))
    if len(poles) != n:
        raise ConfigError(f"pfc_o.observer_poles must have one pole per plant state ({n}), got {len(poles)}")
    for i, p in enumerate(poles):
        _check(abs(p) < 1.0, f"pfc_o.observer_poles[{i}]", "inside the open unit disk (|p| < 1)", p)
    if len(set(poles)) != len(poles):
        raise ConfigError("pfc_o.observer_poles must be distinct")
    return PFCOConfig(clrt_s=clrt, coincidence=tuple(sorted(hs)), observer_poles=poles)


_PHYSICS_POSITIVE = ("bore_mm", "rod_mm", "dead_volume_1_cm3", "dead_volume_2_cm3", "moving_mass_kg", "atmosphere_kPa",
                     "temperature_K", "pwm_period_ms", "stribeck_velocity_mm_s", "smooth_velocity_mm_s")
_PHYSICS_NONNEGATIVE = ("conductance_dm3_s_bar", "valve_delay_ms", "coulomb_N", "static_N", "viscous_N_s_m",
                        "initial_position_mm")


def _parse_physics_plant(raw: dict, plant: PlantConfig) -> PhysicsPlantConfig:
    s = _section(raw, "physics_plant", required=False)
    d = PhysicsPlantConfig()
    kw: dict[str, Any] = {}
    sec = "physics_plant"
    for key in _PHYSICS_POSITIVE:
        kw[key] = _number(f"{sec}.{key}", s.get(key, getattr(d, key)))
        _check(kw[key] > 0, f"{sec}.{key}", "> 0", kw[key])
    for key in _PHYSICS_NONNEGATIVE:
        kw[key] = _number(f"{sec}.{key}", s.get(key, getattr(d, key)))
        _check(kw[key] >= 0, f"{sec}.{key}", ">= 0", kw[key])
    _check(kw["rod_mm"] < kw["bore_mm"], f"{sec}.rod_mm", f"< physics_plant.bore_mm ({_fmt(kw['bore_mm'])})",
           kw["rod_mm"])
    kw["kappa"] = _number(f"{sec}.kappa", s.get("kappa", d.kappa))
    _check(1.0 < kw["kappa"] <= 1.4, f"{sec}.kappa", "in (1, 1.4] (between isothermal and adiabatic)", kw["kappa"])
    kw["critical_ratio"] = _number(f"{sec}.critical_ratio", s.get("critical_ratio", d.critical_ratio))
    _check(0 <= kw["critical_ratio"] < 0.999, f"{sec}.critical_ratio", "in [0, 0.999)", kw["critical_ratio"])
    _check(kw["valve_delay_ms"] < kw["pwm_period_ms"], f"{sec}.valve_delay_ms",
           f"< physics_plant.pwm_period_ms ({_fmt(kw['pwm_period_ms'])})", kw["valve_delay_ms"])
    _check(kw["static_N"] >= kw["coulomb_N"], f"{sec}.static_N", f">= physics_plant.coulomb_N ({_fmt(kw['coulomb_N'])})",
           kw["static_N"])
    _check(kw["initial_position_mm"] <= plant.stroke_mm, f"{sec}.initial_position_mm",
           f"inside the stroke [0, {_fmt(plant.stroke_mm)}] mm", kw["initial_position_mm"])
    kw["friction"] = _choice(f"{sec}.friction", s.get("friction", d.friction), ("exact", "smooth"))
    kw["substeps"] = _integer(f"{sec}.substeps", s.get("substeps", d.substeps))
    _check(1 <= kw["substeps"] <= 1000, f"{sec}.substeps", "in [1, 1000]", kw["substeps"])
    return PhysicsPlantConfig(**kw)


def _parse_safety(raw: dict, plant: PlantConfig, exp: ExperimentConfig) -> SafetyConfig:
    s = _section(raw, "safety", required=False)
    kw = {}
    for key in ("y_min_mm", "y_max_mm", "r_min_mm", "r_max_mm"):
        kw[key] = None if s.get(key) is None else _number(f"safety.{key}", s[key])
    cfg = SafetyConfig(**kw)
    y_lo, y_hi, r_lo, r_hi = Config(plant, MPCConfig(), ObserverConfig(()), NonlinearGainConfig(), exp,
                                    safety=cfg).safety_ranges()
    _check(y_lo < y_hi, "safety.y_min_mm", f"< safety.y_max_mm ({_fmt(y_hi)})", y_lo)
    _check(r_lo < r_hi, "safety.r_min_mm", f"< safety.r_max_mm ({_fmt(r_hi)})", r_lo)
    _check(y_lo <= r_lo and r_hi <= y_hi, "safety.r_min_mm",
           f"and safety.r_max_mm inside the valid measurement range [{_fmt(y_lo)}, {_fmt(y_hi)}] mm", [r_lo, r_hi])
    for i, d in enumerate(exp.distances_mm):
        _check(r_lo <= d <= r_hi, f"experiment.distances_mm[{i}]",
               f"inside the reference range [{_fmt(r_lo)}, {_fmt(r_hi)}] mm (safety.r_min_mm, safety.r_max_mm)", d)
    return cfg


def _check_families(plant: PlantConfig, pc: PerturbationsConfig) -> None:
    """A perturbation family that does not act on the simulated plant must stay at its nominal value."""
    other = PHYSICS_ONLY_FAMILIES if plant.kind == "arx" else LINEAR_ONLY_FAMILIES
    for name in other:
        dist = pc.get(name)
        if not (dist.is_fixed and dist.value == PERTURBATION_FAMILIES[name][0]):
            need = "physics" if plant.kind == "arx" else "arx"
            raise ConfigError(f"perturbations.{name} acts on the {need} plant only; with plant.kind = "
                              f"{plant.kind!r} leave it out")


def parse_config(raw: dict, source: str = "<dict>") -> Config:
    """Validate a raw TOML dictionary into a :class:`Config`."""
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: the top level must be a table")
    for name in raw:
        if name not in _SECTIONS and name not in _PASSTHROUGH_SECTIONS:
            raise ConfigError(
                f"{name}: unknown section [{name}] (known: {', '.join(_SECTIONS)})"
            )
    plant = _parse_plant(raw)
    mpc = _parse_mpc(raw)
    observer = _parse_observer(raw, plant.n + 1)
    gain = _parse_gain(raw)
    exp = _parse_experiment(raw, plant.stroke_mm, plant.Ts)
    cfg = Config(plant=plant, mpc=mpc, observer=observer, nonlinear_gain=gain,
                 experiment=exp, perturbations=_parse_perturbations(raw),
                 montecarlo=_parse_montecarlo(raw), tuning=_parse_tuning(raw), pi=_parse_pi(raw),
                 pfc_o=_parse_pfc_o(raw, plant), physics_plant=_parse_physics_plant(raw, plant),
                 safety=_parse_safety(raw, plant, exp), source=source)
    _check_families(plant, cfg.perturbations)
    _check_horizons(cfg)
    if cfg.tuning.duration_s is not None and cfg.tuning.duration_s > cfg.experiment.duration_s:
        raise ConfigError(f"tuning.duration_s must be <= experiment.duration_s ({_fmt(cfg.experiment.duration_s)} s), "
                          f"got {_fmt(cfg.tuning.duration_s)}")
    if cfg.mpc.du_min is not None or cfg.mpc.du_max is not None:
        _check_rate_feasible(cfg)
    return cfg


def _check_horizons(cfg: Config) -> None:
    """Bounds that join two sections: the delay against the experiment, the plant's powers against Np."""
    delay = cfg.perturbations.get("delay")
    longest = int(delay.support_max())
    steps = [("experiment.duration_s", cfg.steps)]
    if cfg.tuning.duration_s is not None:
        steps.append(("tuning.duration_s", int(round(cfg.tuning.duration_s / cfg.plant.Ts))))
    field = "perturbations.delay" + {"fixed": "", "uniform": ".high", "choice": ".values"}[delay.dist]
    _check(longest <= DELAY_MAX, field, f"<= {DELAY_MAX} samples (the delay line is unrolled in the rollout)", longest)
    for name, n in steps:
        _check(longest < n, field, f"< the {n} samples of the experiment ({name})", longest)
    rho = float(np.max(np.abs(np.linalg.eigvals(np.asarray(cfg.plant.Ap, np.float64)))))
    if rho > 1.0 and cfg.mpc.Np * math.log10(rho) > 300:
        raise ConfigError(f"mpc.Np must be <= {int(300 / math.log10(rho))} for this plant: its largest pole "
                          f"|p| = {rho:.6g} grows by |p|^Np, beyond float64 over {cfg.mpc.Np} samples")


def plant_warnings(cfg: Config) -> list[str]:
    """One-line warnings about an accepted config: a plant pole on or outside the unit circle."""
    poles = np.linalg.eigvals(np.asarray(cfg.plant.Ap, np.float64))
    rho = float(np.max(np.abs(poles)))
    if rho >= 1.0:
        return [f"plant.Ap has a pole with |p| = {rho:.6g} >= 1: the open-loop plant is not stable (an integrating "
                "plant's identified model can be marginal; check plant.Ap)"]
    return []


def _check_rate_feasible(cfg: Config) -> None:
    """Amplitude and rate limits must be jointly feasible from every reachable u(k-1).

    If ``du_min <= 0 <= du_max`` then ``du = 0`` (``eta = 0``) satisfies both
    sets of limits from any ``u(k-1)`` in ``[u_min, u_max]``, so the QP is always
    feasible. If the rate window excludes 0, the input must keep moving, and
    from ``u(k-1) = u_max`` (or ``u_min``) no admissible move exists: reject it.
    """
    lo, hi = cfg.mpc.du_min, cfg.mpc.du_max
    if lo is not None and lo > 0:
        raise ConfigError(
            f"mpc.du_min must be <= 0, got {_fmt(lo)}: with u(k-1) = mpc.u_max ({_fmt(cfg.mpc.u_max)}) "
            "no input satisfies both the rate and the amplitude limits (infeasible)"
        )
    if hi is not None and hi < 0:
        raise ConfigError(
            f"mpc.du_max must be >= 0, got {_fmt(hi)}: with u(k-1) = mpc.u_min ({_fmt(cfg.mpc.u_min)}) "
            "no input satisfies both the rate and the amplitude limits (infeasible)"
        )


def load_config(path: str | Path, overrides: list[str] | None = None) -> Config:
    """Read, override (``section.key=VALUE``) and validate a TOML config file."""
    shown = _show(path)
    if str(path) == "":
        raise ConfigError("the config file name is empty")
    path = Path(path)
    try:
        with open(path, "rb") as f:
            data = f.read(CONFIG_MAX_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError(f"{shown}: no such config file") from None
    except IsADirectoryError:
        raise ConfigError(f"{shown}: is a directory, expected a TOML config file") from None
    except OSError as exc:
        raise ConfigError(f"{shown}: cannot read ({exc.strerror})") from None
    if len(data) > CONFIG_MAX_BYTES:
        raise ConfigError(f"{shown}: larger than {CONFIG_MAX_BYTES // 2**20} MiB, not a config file")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{shown}: not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start}); "
                          "a TOML config must be UTF-8") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{shown}: TOML syntax error: {exc}") from None
    except RecursionError:
        raise ConfigError(f"{shown}: TOML syntax error: arrays or tables nested too deeply") from None
    raw = apply_overrides(raw, overrides or [])
    return parse_config(raw, source=str(path))


def _show(p) -> str:
    """A path for a one-line message: as given, or escaped if it holds a control character."""
    s = str(p)
    return s if s.isprintable() else repr(s)[1:-1]


def apply_overrides(raw: dict, overrides: list[str]) -> dict:
    """Return a copy of ``raw`` with ``section.key=VALUE`` overrides (VALUE in TOML syntax)."""
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in raw.items()}
    for item in overrides:
        if "\n" in item or "\r" in item:
            raise ConfigError(f"--set {item!r}: the value must be one line (a single TOML value)")
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected section.key=VALUE")
        lhs, rhs = item.split("=", 1)
        parts = lhs.strip().split(".")
        if len(parts) != 2 or not all(parts):
            raise ConfigError(f"--set {item!r}: the field must be section.key")
        section, key = parts
        try:
            table = tomllib.loads(f"v = {rhs.strip()}")
        except tomllib.TOMLDecodeError:
            # A bare word is taken as a string, so --set experiment.dtype=float32 works.
            table = {"v": rhs.strip()}
        except RecursionError:
            raise ConfigError(f"--set {lhs.strip()}: the value is nested too deeply") from None
        if set(table) != {"v"}:  # one value, nothing smuggled in after it
            raise ConfigError(f"--set {item!r}: VALUE must be a single TOML value")
        value = table["v"]
        sec = out.setdefault(section, {})
        if not isinstance(sec, dict):
            raise ConfigError(f"--set {item!r}: {section} is not a section")
        sec[key] = value
    return out


def replace(cfg: Config, changes: dict) -> Config:
    """``cfg`` with ``{"section.key": value}`` edits, validated again (ConfigError names the key)."""
    raw = config_to_dict(cfg)
    for dotted, value in changes.items():
        section, _, key = dotted.partition(".")
        if section not in raw or not key:
            raise ConfigError(f"{dotted}: not a section.key of the config")
        raw[section][key] = value
    return parse_config(raw, source=cfg.source)


def config_to_dict(cfg: Config) -> dict:
    """The config as a plain TOML-ready dictionary (optional keys left out when unset)."""
    out: dict[str, dict] = {}
    for name in _SECTIONS:
        if name == "perturbations":
            pc = cfg.perturbations
            sec = {"pwm_quantise": pc.pwm_quantise, "end_stops": pc.end_stops}
            for fam, dist in pc.families:
                sec[fam] = _distribution_to_dict(dist)
            out[name] = sec
            continue
        if name == "tuning":
            out[name] = _tuning_to_dict(cfg.tuning)
            continue
        sec = {k: _plain(v) for k, v in dataclasses.asdict(getattr(cfg, name)).items() if v is not None}
        if sec or name != "safety":  # [safety] with every range derived from the stroke is left out
            out[name] = sec
    return out


def _tuning_to_dict(t: TuningConfig) -> dict:
    sec = {f.name: _plain(getattr(t, f.name)) for f in dataclasses.fields(t)
           if f.name not in ("weights", "grid") and getattr(t, f.name) is not None}
    sec["weights"] = dataclasses.asdict(t.weights)
    g = t.grid
    grid: dict[str, Any] = {"mode": g.mode, "samples": g.samples, "seed": g.seed, "chunk_size": g.chunk_size}
    for a in g.axes:
        grid[a.name] = (_plain(a.values) if a.values is not None
                        else {"low": a.low, "high": a.high, "n": a.n, "scale": a.scale})
    sec["grid"] = grid
    return sec


def _distribution_to_dict(d: Distribution) -> dict:
    keys = {"fixed": ("value",), "uniform": ("low", "high"), "normal": ("mean", "std"),
            "lognormal": ("mean", "sigma"), "choice": ("values", "p")}[d.dist]
    return {"dist": d.dist, **{k: _plain(getattr(d, k)) for k in keys}}


def _plain(v: Any) -> Any:
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    return v
