"""The configuration's schema: every section a frozen dataclass, every field declared once.

Each field carries its default and, in ``dataclasses.field(metadata=meta(...))``, the rule a
value must satisfy, its unit and a one-line meaning. :mod:`ngmpc_jax.config.parse` validates
any section from these declarations (and the rules that join fields, each a small function);
nothing else restates a default or a range.

Rules (``meta(rule=...)``), written as the error message shows them:

* ``"> 0"``, ``">= 1"``, ``"< 1"``, ``"<= 10"``: a comparison;
* ``"[1, 1000]"``, ``"[0, 1)"``, ``"(0, 1)"``: an interval (numbers may be written ``1e7`` or ``2^32``);
* a tuple of strings: the allowed choices.

For a vector the rule holds for every entry, for a ``[low, high]`` pair (``tuple[float, float]``)
for both ends. The message is ``section.key must be RULE[ UNIT][ (WHY)], got VALUE``; ``say``
replaces the rule's text, ``show_unit`` appends the unit.

Matrices are stored as tuples so the objects are hashable (static arguments of jitted functions).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import field

import numpy as np

from ..limits import MIN_KNL_MARGIN, MIN_SPECTRAL_RADIUS_MARGIN, PWM_LIMIT
from .fields import _nonneg, _pos, default_of, meta, view  # noqa: F401  (re-exported)
from .schema_physics import PhysicsPlantConfig  # noqa: F401  (a section of its own module)

# Upper bounds, each with its reason (a config past them would run out of memory or for hours).
PLANT_MAX_ORDER = 20         # ARX models of this rig are order 3; the rank tests raise A to the power n + 1
_MAX_ABS = "1e6"
PLANT_MAX_ABS = float(_MAX_ABS)  # |entries| of Ap, Bp, Cp: the observability matrix holds C A^(n+1), which must
#                                  stay finite (1e6-scale entries of a 20-state model stay below 1e150)
MPC_MAX_NP = 1000            # the design scans Np prediction steps and the plant's powers A^Np must stay finite
MPC_MAX_N = 20               # Laguerre terms: eta has N entries; the QP's vertex has N active rows (the paper: 3)
MPC_MAX_CONSTRAINED = 50     # QP rows (2 m - 1 with rate limits); the in-loop QP runs 3 (rows + N) iterations
PWM_MAX = PWM_LIMIT          # the valves are driven by an 8-bit PWM: |u| <= 255 counts (ngmpc_jax.limits)
DELAY_MAX = 100              # perturbations.delay, samples: the delay line is unrolled in the rollout (compile
#                              time grows ~0.2 s per sample); 100 samples is 1 s at Ts = 10 ms, 50x the paper's 2
DISTANCES_MAX = 1000         # experiment.distances_mm: every distance multiplies every batch
CONFIG_MAX_BYTES = 16 * 2**20  # a config is a few kB; refuse to read /dev/zero or a stray archive


class ConfigError(ValueError):
    """A configuration value is missing, malformed or out of range.

    The message is one line that names the field (``section.key``).
    """


_ABS = dict(rule=f"[-{_MAX_ABS}, {_MAX_ABS}]", why="larger entries overflow the model's rank tests")
_PWM = f"[{-PWM_LIMIT:g}, {PWM_LIMIT:g}]"
_DU = f"[{-2 * PWM_LIMIT:g}, {2 * PWM_LIMIT:g}]"
_DISK = dict(rule="(-1, 1)", say="inside the open unit disk", why="|p| < 1")
_FLOOR = "the certification floor; ngmpc verify refuses less"
_SEED = f"[0, {2**32 - 1}]"


@dataclasses.dataclass(frozen=True)
class PlantConfig:
    Ap: tuple[tuple[float, ...], ...] = field(metadata=meta(**_ABS, doc="state matrix of eq. (1), n x n"))
    Bp: tuple[float, ...] = field(metadata=meta(**_ABS, doc="input vector of eq. (1), n entries"))
    Cp: tuple[float, ...] = field(metadata=meta(**_ABS, doc="output vector of eq. (1), n entries"))
    Ts: float = field(default=0.01, metadata=meta("> 0", "s", "sample time", show_unit=True))
    supply_pressure_MPa: float = field(default=0.6, metadata=meta("> 0", "MPa", "supply pressure (gauge) of the physics plant (plant.kind = 'physics'); no effect on the ARX plant, whose model holds at the pressure it was identified at (perturbations.gain models a change there; a warning says so)"))
    stroke_mm: float = field(default=200.0, metadata=meta("> 0", "mm", "cylinder stroke", show_unit=True))
    kind: str = field(default="arx", metadata=meta(("arx", "physics"), "", "the simulated plant: the identified "
                                                   "model (Ap, Bp, Cp) or the physics model of [physics_plant]"))

    @property
    def n(self) -> int:
        return len(self.Ap)


@dataclasses.dataclass(frozen=True)
class MPCConfig:
    Np: int = field(default=20, metadata=meta(f"[1, {MPC_MAX_NP}]", "samples", "prediction horizon",
                                              why="the design scans the horizon"))
    N: int = field(default=3, metadata=meta(f"[1, {MPC_MAX_N}]", "", "number of Laguerre terms",
                                            why="Laguerre terms"))
    alpha: float = field(default=0.1, metadata=meta("[0, 1)", "", "Laguerre scaling factor"))
    R: float = field(default=0.1, metadata=meta("> 0", "", "weight on eta (eq. 19)"))
    u_min: float = field(default=-PWM_LIMIT, metadata=meta(
        _PWM, "PWM counts", "lower valve command limit", why=f"the valves' PWM is 8-bit: |u| <= {PWM_LIMIT:g} counts"))
    u_max: float = field(default=PWM_LIMIT, metadata=meta(
        _PWM, "PWM counts", "upper valve command limit", why=f"the valves' PWM is 8-bit: |u| <= {PWM_LIMIT:g} counts"))
    n_constrained: int = field(default=1, metadata=meta(
        f"[1, {MPC_MAX_CONSTRAINED}]", "samples", "samples over which the limits are enforced (eq. 26)",
        why="QP rows; the in-loop QP's cost grows with them"))
    du_min: float | None = field(default=None, metadata=meta(
        _DU, "PWM counts per sample", "lower rate limit (optional)", show_unit=True,
        why=f"the widest move inside {_PWM}"))
    du_max: float | None = field(default=None, metadata=meta(
        _DU, "PWM counts per sample", "upper rate limit (optional)", show_unit=True,
        why=f"the widest move inside {_PWM}"))
    qp_iterations: int = field(default=0, metadata=meta("[0, 1000]", "", "QP iteration limit",
                                                        why="0: automatic"))


@dataclasses.dataclass(frozen=True)
class ObserverConfig:
    poles: tuple[float, ...] = field(metadata=meta(**_DISK, doc="observer poles, one per augmented state (n + 1)"))


@dataclasses.dataclass(frozen=True)
class NonlinearGainConfig:
    k: float = field(default=12.0, metadata=meta(">= 0", "1/mm", "steepness of k_nl (eq. 27)", why="k = 0 is CMPC"))
    e_max: float = field(default=0.1, metadata=meta("> 0", "mm", "saturation of the error in k_nl (eq. 28)",
                                                    show_unit=True))


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    distances_mm: tuple[float, ...] = field(default=(50.0, 100.0, 150.0), metadata=meta(
        None, "mm", "step distances: the moves from start_mm (negative: retract), each ending inside the stroke"))
    start_mm: float = field(default=0.0, metadata=meta(
        None, "mm", "where every experiment starts, at rest (rod, observer and controller: a bumpless start)"))
    profile: tuple[tuple[float, float], ...] = field(default=(), metadata=meta(
        None, "", "a reference profile, [[time_s, r_mm], ...] from time 0: one experiment of these steps in place "
        "of distances_mm, each step scored as the move from the reference before it"))
    duration_s: float = field(default=20.0, metadata=meta("> 0", "s", "length of one experiment", show_unit=True))
    settling_band: float = field(default=0.02, metadata=meta("(0, 1)", "", "settling band, fraction of the step"))
    dtype: str = field(default="float64", metadata=meta(("float32", "float64"), "", "controller arithmetic"))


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


# The parameters of each kind of distribution, in the order a config lists them.
DISTRIBUTIONS = {"fixed": ("value",), "uniform": ("low", "high"), "normal": ("mean", "std"),
                 "lognormal": ("mean", "sigma"), "choice": ("values", "p")}

# Family -> (nominal value, lower bound of its parameters, integer?, meaning). The one place
# the nominal (unperturbed) value of each family is written.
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


def nominal(family: str):
    """The nominal (unperturbed) value of a perturbation family."""
    return PERTURBATION_FAMILIES[family][0]


@dataclasses.dataclass(frozen=True)
class PerturbationsConfig:
    families: tuple[tuple[str, Distribution], ...] = field(default=(), metadata=meta(
        kind="families", doc="one distribution per family of PERTURBATION_FAMILIES (absent: nominal)"))
    pwm_quantise: bool = field(default=False, metadata=meta(doc="round u to whole PWM counts"))
    end_stops: bool = field(default=False, metadata=meta(doc="the rod stops at 0 and at the stroke"))

    def get(self, name: str) -> Distribution:
        for k, v in self.families:
            if k == name:
                return v
        return Distribution("fixed", value=float(nominal(name)))


@dataclasses.dataclass(frozen=True)
class MonteCarloConfig:
    overshoot_limit_pct: float = _nonneg(10.0, "%", "a scenario overshooting more than this fails", show_unit=True)
    hunting_limit_mm: float = _pos(0.5, "mm", "peak-to-peak of y over the last second above this: hunting",
                                   show_unit=True)
    chunk_size: int = field(default=16384, metadata=meta(">= 1", "", "the most scenarios in a chunk (all chunks run "
                                                         "the same number)"))
    envelope_scenarios: int = field(default=256, metadata=meta(">= 0", "", "scenarios whose trajectories make the "
                                                               "envelope plot"))
    dtype: str = field(default="float32", metadata=meta(("float32", "float64"), "", "controller arithmetic"))


TUNABLE = ("k", "e_max", "R", "alpha", "poles")   # the default tuned set (the paper's parameters)
# Every parameter the tuner may move: TUNABLE and the anti-hunting options of [anti_hunting] (issue 17).
TUNABLE_ALL = TUNABLE + ("deadband_mm", "u_comp_pwm")


@dataclasses.dataclass(frozen=True)
class AntiHuntingConfig:
    """Options that end hunting (stick-slip limit cycles) near the target (:mod:`ngmpc_jax.controller`).

    Off by default: then the controller is the paper's, bit for bit. The exported controller
    (real-time, C, MATLAB), the population search and the grid use the exact rules; the gradient
    and hybrid tuners the smooth ones, of the widths below, so that gradients reach
    ``deadband_mm`` and ``u_comp_pwm``.
    """

    deadband: str = field(default="off", metadata=meta(("off", "hold", "freeze"), "", "error dead band: off; hold "
                          "(|e| < deadband_mm: du = 0, the command is held); freeze (|e| < deadband_mm: the error "
                          "state fed to the law is 0, the integral action frozen, the damping of dxhat kept)"))
    deadband_mm: float = field(default=0.0, metadata=meta("[0, 50]", "mm", "half-width of the dead band around "
                                                          "the reference", show_unit=True))
    deadband_smooth_mm: float = _pos(0.05, "mm", "the gradient tuners' blend width: w(e) = sigmoid((|e| - deadband_mm) / "
                                     "this) instead of the exact step", show_unit=True)
    friction_comp: bool = field(default=False, metadata=meta(doc="add u_comp_pwm sign(r - yhat) to the command "
                                                             "outside the dead band (valve dead zone and friction)"))
    u_comp_pwm: float = field(default=0.0, metadata=meta("[0, 255]", "PWM counts", "friction / dead-zone "
                                                         "compensation amplitude", show_unit=True))
    comp_smooth_mm: float = _pos(0.05, "mm", "the gradient tuners' smooth sign: tanh((r - yhat) / this) instead of sign",
                                 show_unit=True)

    @property
    def on(self) -> bool:
        return self.deadband != "off" or self.friction_comp


@dataclasses.dataclass(frozen=True)
class PIConfig:
    """The PI baseline (the paper gives no gains; these are starting points, not the paper's)."""

    kp: float = _nonneg(5.0, "PWM counts per mm", "proportional gain")
    ki: float = _nonneg(1.0, "PWM counts per (mm s)", "integral gain")
    anti_windup: str = field(default="clamping", metadata=meta(("clamping", "back-calculation"), "", "anti-windup"))
    kaw: float = _nonneg(1.0, "1/s", "back-calculation gain")


@dataclasses.dataclass(frozen=True)
class PFCOConfig:
    """The PFC-O baseline (the paper gives no parameters; starting points, not the paper's)."""

    clrt_s: float = _pos(0.5, "s", "closed-loop response time", show_unit=True)
    coincidence: tuple[int, ...] = field(default=(10,), metadata=meta(
        "[1, 200]", "samples", "coincidence points", show_unit=True, why="the design unrolls the horizon"))
    observer_poles: tuple[float, ...] = field(default=(0.5, 0.55, 0.6), metadata=meta(
        **_DISK, doc="internal-model observer, one pole per plant state"))


@dataclasses.dataclass(frozen=True)
class TuningWeights:
    """Weights of the tuning objective's terms (see :mod:`tuning.objective`)."""

    itae: float = _nonneg(1.0, "", "integral of time x |error|")
    overshoot: float = _nonneg(0.1, "", "soft overshoot, %")
    settling: float = _nonneg(1.0, "", "soft settling time, s")
    effort: float = _nonneg(0.0, "", "mean (u / 255)^2")
    chatter: float = _nonneg(0.01, "", "mean (du / 255)^2")
    hunting: float = _nonneg(0.0, "", "RMS error over the last second, mm (a limit cycle or a stuck offset)")
    noise: float = _nonneg(0.1, "", "noise-driven command standard deviation, % of full scale")
    stability: float = _nonneg(10.0, "", "penalty outside the certified region")


@dataclasses.dataclass(frozen=True)
class GridAxis:
    """One grid axis: ``n`` points from ``low`` to ``high`` (``scale`` linear or log), or ``values``.

    For ``poles`` the value is the first (slowest-listed) observer pole; the others keep
    their spacing from ``observer.poles``.
    """

    name: str
    low: float | None = field(default=None, metadata=meta(doc="first point"))
    high: float | None = field(default=None, metadata=meta(doc="last point"))
    n: int | None = field(default=None, metadata=meta("[2, 10000]", "", "number of points"))
    scale: str = field(default="linear", metadata=meta(("linear", "log"), "", "spacing of the points"))
    values: tuple[float, ...] | None = field(default=None, metadata=meta(doc="the points, instead of a range"))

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

    mode: str = field(default="grid", metadata=meta(("grid", "random"), "", "product of the axes, or random draws"))
    samples: int = field(default=256, metadata=meta("[1, 1e7]", "", "random draws (mode = 'random')"))
    seed: int = field(default=0, metadata=meta("[0, 2^32)", "", "seed of the random draws"))
    chunk_size: int = field(default=64, metadata=meta(">= 1", "", "points per chunk"))
    axes: tuple[GridAxis, ...] = field(default=(
        GridAxis("k", 2.0, 40.0, 13, "log"),
        GridAxis("e_max", 0.01, 1.0, 13, "log"),
    ), metadata=meta(kind="axes", doc="one axis per tunable parameter: the keys of [tuning.grid] not above"))


@dataclasses.dataclass(frozen=True)
class TuningConfig:
    """``ngmpc tune``: parameters, bounds, optimiser, objective, margins, scenario batch."""

    tuned: tuple[str, ...] = field(default=TUNABLE, metadata=meta(TUNABLE_ALL, "", "the tuned parameters",
                                                                  kind="names"))
    k: tuple[float, float] = field(default=(0.5, 40.0), metadata=meta("> 0", "1/mm", "bounds of k",
                                                                      why="log-scaled"))
    e_max: tuple[float, float] = field(default=(0.01, 5.0), metadata=meta("> 0", "mm", "bounds of e_max",
                                                                         why="log-scaled"))
    R: tuple[float, float] = field(default=(1e-3, 10.0), metadata=meta("> 0", "", "bounds of R", why="log-scaled"))
    alpha: tuple[float, float] = field(default=(0.0, 0.9), metadata=meta("[0, 1)", "", "bounds of alpha"))
    poles: tuple[float, float] = field(default=(0.0, 0.95), metadata=meta("(-1, 1)", "", "bounds of the observer "
                                                                         "poles"))
    deadband_mm: tuple[float, float] = field(default=(0.0, 3.0), metadata=meta(
        "[0, 50]", "mm", "bounds of anti_hunting.deadband_mm (linear)"))
    u_comp_pwm: tuple[float, float] = field(default=(0.0, 80.0), metadata=meta(
        "[0, 255]", "PWM counts", "bounds of anti_hunting.u_comp_pwm (linear)"))
    method: str = field(default="population", metadata=meta(("gradient", "population", "hybrid"), "", "the tuner: "
                        "gradient (optax from the start and random restarts), population (CMA-ES, each generation one "
                        "batched rollout) or hybrid (population, then gradient from its best candidates); the default "
                        "won benchmarks/tuners.py (docs/tuners.md)"))
    population: int = field(default=24, metadata=meta("[4, 4096]", "", "candidates per generation (population and "
                                                      "hybrid)"))
    generations: int = field(default=40, metadata=meta("[1, 100000]", "", "budget of the population search, in "
                                                       "generations of `population` candidates (a restart's larger "
                                                       "generation counts as several)"))
    sigma0: float = field(default=1.0, metadata=meta("> 0", "", "initial step size of the population search, in "
                                                     "theta units"))
    explore_generations: int = field(default=2, metadata=meta("[0, 100000]", "", "first generations drawn over the "
                                                              "whole search space (then CMA-ES from the best)"))
    population_restarts: int = field(default=9, metadata=meta("[0, 30]", "", "restarts of the population search "
                                                              "once a CMA-ES run has converged (IPOP; with "
                                                              "population_blocks, of each group's search)"))
    population_growth: int = field(default=2, metadata=meta("[1, 8]", "", "factor of the population at each "
                                                            "restart, up to 4096 (not with population_blocks: the "
                                                            "groups share each generation)"))
    population_blocks: bool = field(default=True, metadata=meta(doc="with a gain schedule, one search per "
                                    "distance group (the schedule's objective is a sum over the groups), sampled "
                                    "together: each generation is still one batched rollout"))
    optimizer: str = field(default="adam", metadata=meta(("adam", "sgd"), "", "optimiser"))
    learning_rate: float = field(default=0.15, metadata=meta("> 0", "", "learning rate"))
    schedule: str = field(default="cosine", metadata=meta(("constant", "cosine", "exponential"), "",
                                                          "learning-rate schedule"))
    steps: int = field(default=150, metadata=meta("[1, 100000]", "", "optimiser steps"))
    clip_norm: float = field(default=1.0, metadata=meta("> 0", "", "gradient clipping (global norm)"))
    restarts: int = field(default=4, metadata=meta("[1, 1024]", "", "restarts, run together"))
    restart_spread: float = field(default=1.0, metadata=meta(">= 0", "", "std of the random restarts around the "
                                                             "start, in theta units"))
    patience: int = field(default=25, metadata=meta("[1, 100000]", "", "steps without improvement before stopping"))
    rel_tol: float = field(default=1e-4, metadata=meta(">= 0", "", "relative improvement that counts"))
    gradient: str = field(default="auto", metadata=meta(("auto", "forward", "reverse"), "", "differentiation mode"))
    n_plants: int = field(default=32, metadata=meta("[0, 1000000]", "", "perturbed plants in the batch"))
    batch_friction: str = field(default="lugre", metadata=meta(("lugre", "exact"), "", "the physics plant's friction "
                                "in the batch: LuGre (smooth, holds the rod; gradients reach the gains) or exact "
                                "stick/slip (as the held-out acceptance; tuning.method = 'population' only; PI and "
                                "PFC-O, tuned by gradient, keep LuGre)"))
    seed: int = field(default=1, metadata=meta(_SEED, "", "seed of the batch and the restarts"))
    holdout_seed: int = field(default=1000, metadata=meta(_SEED, "", "seed of the held-out Monte Carlo"))
    holdout_n: int = field(default=1000, metadata=meta("[1, 10000000]", "", "held-out Monte Carlo scenarios"))
    batches: int = field(default=1, metadata=meta("[1, 64]", "", "independent searches, each on its own batch and "
                         "search seed (tuning.seed, seed + 1, ...); with more than one, the gains that fail on the fewest "
                         "of tuning.validation_n plants from tuning.validation_seed are kept (a batch of n_plants can "
                         "mislead the search: README, Tuning; NG-CMPC and CMPC: PI and PFC-O tune once)"))
    validation_n: int = field(default=500, metadata=meta("[1, 10000000]", "", "validation Monte Carlo scenarios "
                              "that choose among tuning.batches searches (the batch's friction, real quantisers)"))
    validation_seed: int = field(default=2000, metadata=meta(_SEED, "", "seed of the validation Monte Carlo"))
    dtype: str = field(default="float64", metadata=meta(("float32", "float64"), "", "controller arithmetic"))
    checkpoint_every: int = field(default=10, metadata=meta("[0, 100000]", "samples", "checkpointed scan blocks"))
    duration_s: float | None = field(default=None, metadata=meta(
        ">= 1", "s", "horizon of the tuning batch (default: experiment.duration_s)", show_unit=True,
        why="the steady-state window is the last second"))
    aggregation: str = field(default="cvar", metadata=meta(("mean", "cvar", "smooth_max"), "",
                                                           "across scenarios"))
    cvar_beta: float = field(default=0.8, metadata=meta("(0, 1)", "", "CVaR level"))
    smooth_max_tau: float = field(default=0.1, metadata=meta("> 0", "", "smooth-max temperature"))
    spectral_radius_margin: float = field(default=MIN_SPECTRAL_RADIUS_MARGIN, metadata=meta(
        f"[{MIN_SPECTRAL_RADIUS_MARGIN:g}, 1)", "", "certified: rho(k_nl = 1) <= 1 - margin", why=_FLOOR))
    knl_margin: float = field(default=MIN_KNL_MARGIN, metadata=meta(
        f"[{MIN_KNL_MARGIN:g}, 10]", "", "certified: (1 + knl_margin) k_nl(e_max) below the bound", why=_FLOOR))
    weights: TuningWeights = field(default=TuningWeights(), metadata=meta(doc="[tuning.weights]"))
    grid: GridConfig = field(default=GridConfig(), metadata=meta(doc="[tuning.grid]"))


@dataclasses.dataclass(frozen=True)
class SafetyConfig:
    """What the controller accepts (:mod:`ngmpc_jax.controller`), mm. ``None``: from the stroke.

    A measurement outside ``[y_min_mm, y_max_mm]`` (default: one stroke beyond either end,
    which no encoder on the rod can report) is a sensor fault: the valves shut and the
    observer runs on its model until good samples return. A reference outside
    ``[r_min_mm, r_max_mm]`` (default: the stroke) is clamped to it.
    """

    y_min_mm: float | None = field(default=None, metadata=meta(None, "mm", "lowest valid measurement "
                                                               "(default: -stroke)"))
    y_max_mm: float | None = field(default=None, metadata=meta(None, "mm", "highest valid measurement "
                                                               "(default: 2 stroke)"))
    r_min_mm: float | None = field(default=None, metadata=meta(None, "mm", "lowest reference (default: 0)"))
    r_max_mm: float | None = field(default=None, metadata=meta(None, "mm", "highest reference (default: stroke)"))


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
    anti_hunting: AntiHuntingConfig = AntiHuntingConfig()
    source: str = "<dict>"

    def safety_ranges(self) -> tuple[float, float, float, float]:
        """``(y_min, y_max, r_min, r_max)`` in mm, the defaults filled in from ``plant.stroke_mm``."""
        return safety_ranges(self.safety, self.plant.stroke_mm)

    @property
    def steps(self) -> int:
        """Number of samples in one experiment, round(duration_s / Ts)."""
        return int(round(self.experiment.duration_s / self.plant.Ts))


def safety_ranges(s: SafetyConfig, stroke: float) -> tuple[float, float, float, float]:
    """``(y_min, y_max, r_min, r_max)`` in mm of ``s``, the unset ones from the stroke."""
    pick = lambda v, d: d if v is None else v  # noqa: E731
    return (pick(s.y_min_mm, -stroke), pick(s.y_max_mm, 2.0 * stroke), pick(s.r_min_mm, 0.0), pick(s.r_max_mm, stroke))


# Section name -> (dataclass, required?), in the order they are parsed and written.
SECTIONS: dict[str, tuple[type, bool]] = {
    "plant": (PlantConfig, True),
    "mpc": (MPCConfig, True),
    "observer": (ObserverConfig, True),
    "nonlinear_gain": (NonlinearGainConfig, True),
    "experiment": (ExperimentConfig, True),
    "perturbations": (PerturbationsConfig, False),
    "montecarlo": (MonteCarloConfig, False),
    "tuning": (TuningConfig, False),
    "pi": (PIConfig, False),
    "pfc_o": (PFCOConfig, False),
    "physics_plant": (PhysicsPlantConfig, False),
    "safety": (SafetyConfig, False),
    "anti_hunting": (AntiHuntingConfig, False),
}
# Sections later issues add; accepted and kept verbatim so a config written for a
# newer feature still loads for the commands that do not use it.
PASSTHROUGH_SECTIONS = frozenset()
