"""``ngmpc calibrate CONFIG --measured STEPS.csv``: the plant, or its perturbation ranges, fitted to a
rig's own closed-loop logs.

``STEPS.csv`` is compare's step log (:func:`ngmpc_jax.logs.read_steps_csv`: ``experiment, time_s,
r_mm, y_mm, u_pwm``; what ``ngmpc run-loop`` writes and a rig's DAQ can log). Each experiment is a
step from rest at its first measured position to a constant reference, as ``ngmpc compare`` takes
it (:func:`ngmpc_jax.compare.check_step`), run on the rig by ``controller`` with the config's gains
(or ``--gains``). Every candidate plant runs every experiment in one batched rollout: from rest at
the measured start (bumpless), the same reference, the same controller, for the experiment's own
length. What is fitted depends on ``plant.kind``:

- **physics**: the ``[physics_plant]`` parameters of :data:`tuning.physics_calibrate.SPACE` (and
  LuGre's bristles), to minimise the mean over experiments of the mean-square position error
  between the measured and the simulated trajectory (mm^2). The search is the one the Table 2
  calibration uses (:func:`tuning.physics_calibrate.local_search`), started from the config's
  ``[physics_plant]``.
- **arx** (the identified linear model): the model is kept; each experiment gets its own values of
  the perturbation families :data:`FIT_FAMILIES` (one drive gain, one valve dead-zone on both
  sides, a transport delay) that reproduce it best, searched in the ranges of
  :data:`tuning.calibrate.BOUNDS`. The proposed ``[perturbations]`` ranges cover the values fitted
  over all experiments (:func:`proposed_ranges`), so that Monte Carlo and the tuner see plants like
  the ones logged.

:func:`write_outputs` writes ``calibrated.toml`` (the config with what was fitted),
``calibration.md`` and ``calibration.json`` (per experiment: the RMS position error before and
after, the step metrics measured and simulated on the calibrated config, and the fitted values
with their ranges) and ``calibration_<experiment>.png`` (measured, simulated before and after).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ngmpc_jax.config import Config, replace

from .calibrate import BOUNDS, MAX_DELAY, perturbation_of
from .physics_calibrate import candidate_config, candidate_plants, local_search, space_of, space_point

__all__ = ["FIT_FAMILIES", "fit_space", "TrajectoryCalibration", "experiments_of", "trajectory_mse",
           "calibrate_trajectories", "proposed_ranges", "write_outputs", "summary_line", "is_step_log"]

# The families fitted per experiment on the linear plant (name, low, high, log scale). One dead-zone for both
# directions: a step log excites the moving direction and the small corrections of the other one alike. The
# Coulomb loss and stiction are not fitted: past the dead-zone the drive is gain (u - dz) - c = gain (u - dz - c /
# gain), so a step log cannot tell c from dz, and the dead-zone carries both (measured: fitting all four left the
# RMS error where three leave it, with c anywhere in its range).
# Searched as (full-drive gain, dead-zone, delay): a saturated move sees only gain (u_max - dz), so "drive" =
# gain (u_max - dz) / u_max and dz are the coordinates along and across that ridge (gain = drive u_max / (u_max - dz)).
FIT_FAMILIES = (("drive", BOUNDS["gain"][0], 3.0, True), ("deadzone", 0.0, BOUNDS["deadzone_extend"][1], False),
                ("delay", 0.0, float(MAX_DELAY), False))


def fit_space(cfg: Config) -> tuple:
    """:data:`FIT_FAMILIES` with the dead-zone below 0.9 u_max (a wider one leaves no drive to fit)."""
    dz_hi = min(BOUNDS["deadzone_extend"][1], 0.9 * cfg.mpc.u_max)
    return tuple((n, lo, dz_hi if n == "deadzone" else hi, log) for n, lo, hi, log in FIT_FAMILIES)
RANGE_MARGIN = 0.1   # proposed ranges reach this fraction of their span (or of the value) beyond the fitted values


def is_step_log(path) -> bool:
    """Whether ``path``'s header is a step log's (``experiment``, ``time_s``, ...) rather than a table."""
    try:
        with open(path, encoding="utf-8") as f:
            for line in f:
                if line.strip() and not line.lstrip().startswith("#"):
                    cols = [c.strip() for c in line.split(",")]
                    return "experiment" in cols and "time_s" in cols
    except (OSError, UnicodeDecodeError):
        return False
    return False


@dataclasses.dataclass(frozen=True)
class _Experiments:
    names: tuple
    start: np.ndarray      # (E,) mm, measured y at the first sample
    ref: np.ndarray        # (E,) mm, the constant reference
    length: np.ndarray     # (E,) samples
    y: np.ndarray          # (E, T) measured position, NaN past each experiment's end
    mask: np.ndarray       # (E, T) bool


def experiments_of(cfg: Config, logged: dict, source: str) -> _Experiments:
    """The logged steps (``read_steps_csv``'s dict), each checked as compare checks it."""
    from ngmpc_jax.compare import check_step
    from ngmpc_jax.logs import LogError

    if not logged:
        raise LogError(f"{source}: no experiments")
    rs, y0s, ns = [], [], []
    for name, cols in logged.items():
        r, y0 = check_step(name, cols, cfg, source)
        rs.append(r)
        y0s.append(y0)
        ns.append(int(cols["time_s"].size))
    T = max(ns)
    y = np.full((len(ns), T), np.nan)
    for i, cols in enumerate(logged.values()):
        y[i, :ns[i]] = cols["y_mm"]
    return _Experiments(tuple(logged), np.asarray(y0s), np.asarray(rs), np.asarray(ns), y, np.isfinite(y))


def _loop(cfg: Config, controller: str, steps: int):
    from ngmpc_jax.loop import LoopSpec

    # the rollout takes each experiment's start and reference directly: the config's own experiment only has to
    # stay valid with a start at 0
    edits = {"experiment.duration_s": steps * cfg.plant.Ts, "experiment.start_mm": 0.0, "experiment.profile": [],
             "experiment.distances_mm": [0.5 * cfg.plant.stroke_mm]}
    run = replace(cfg, edits)
    return LoopSpec.from_config(run, controller, dtype="float64", trajectories=True, smooth=False)


def trajectory_mse(cfg: Config, ex: _Experiments, controller: str, params, n_cand: int, *, plants=None,
                   perturbation=None, trajectories: bool = False):
    """``(n_cand, E)`` mean-square position error (mm^2) of each candidate on each experiment: the
    rollout's scenario ``c E + e`` is candidate ``c`` on experiment ``e``. ``plants`` (a batched
    physics plant, as :func:`candidate_plants` makes it) or ``perturbation`` (``(Perturbation,
    PerturbationStatic)`` of the linear plant, each leaf ``(n_cand E,)`` in that order) say what the
    candidates are. With ``trajectories``
    also the simulated ``(ys, us)``, each ``(n_cand, E, T)``."""
    import jax.numpy as jnp

    from ngmpc_jax.closed_loop import rollout
    from ngmpc_jax.model import plant_from_config

    E, T = ex.y.shape
    design = plant_from_config(cfg.plant)
    kw = {}
    if perturbation is not None:
        kw = {"perturbation": perturbation[0], "perturbation_static": perturbation[1]}
    res = rollout(_loop(cfg, controller, T), params, jnp.asarray(np.tile(ex.ref, n_cand)),
                  design if plants is None else plants, design, start_mm=np.tile(ex.start, n_cand), **kw)
    ys = np.asarray(res.ys, np.float64).reshape(n_cand, E, T)
    d = np.where(ex.mask[None], ys - np.where(ex.mask, ex.y, 0.0)[None], 0.0)
    mse = np.sum(d * d, axis=2) / ex.length[None]
    mse = np.where(np.isfinite(mse), mse, np.inf)
    if trajectories:
        return mse, ys, np.asarray(res.us, np.float64).reshape(n_cand, E, T)
    return mse


@dataclasses.dataclass
class TrajectoryCalibration:
    cfg: Config                 # the calibrated config
    fitted: str                 # "physics_plant" or "perturbations"
    controller: str
    source: str
    names: tuple
    rms_before: np.ndarray      # (E,) mm, the config as given
    rms_after: np.ndarray       # (E,) mm, the calibrated config
    values: dict                # physics: the point of SPACE; perturbations: {experiment: {family: value}}
    space: tuple                # what was searched: (name, low, high, log)
    ranges: dict                # perturbations: {family: Distribution fields}; physics: {}
    evaluated: int
    experiments: list           # per experiment: name, start_mm, distance_mm, t, r, y, y_before, y_after,
                                # measured and simulated (after) step metrics


def _chunked(score, cands: list, chunk: int) -> np.ndarray:
    out = []
    for s in range(0, len(cands), chunk):
        part = cands[s:s + chunk]
        part = part + [part[-1]] * (chunk - len(part))   # one compiled shape
        out.append(score(part)[:min(chunk, len(cands) - s)])
    return np.concatenate(out)


def _physics(cfg, ex, controller, params, rng, n_random, rounds, chunk, say):
    E = len(ex.names)

    fr = cfg.physics_plant.friction   # the config's own (compare and simulate run it too)

    def score(cands):
        plants = candidate_plants(cfg, cands, E, friction=fr)
        return trajectory_mse(cfg, ex, controller, params, len(cands), plants=plants).mean(1)

    space = space_of(cfg)
    start = {k: v for k, v in space_point(cfg).items() if k in {n for n, *_ in space}}
    say(f"physics parameters: {n_random + 1} random candidates, then {rounds} rounds of {chunk} "
        f"({E} experiment(s) each)")
    values, _, n_eval = local_search(lambda cs: _chunked(score, cs, chunk), space, [start], rng, n_random=n_random,
                                     rounds=rounds, per_round=chunk, elite=6, spread=0.35, log=say)
    return candidate_config(cfg, values), values, space, {}, n_eval


def _pert_values(c: dict, u_max: float) -> dict:
    dz = c["deadzone"]
    # dz <= 0.9 u_max (fit_space), so the gain stays finite
    return {"gain": c["drive"] * u_max / (u_max - dz), "deadzone_extend": dz, "deadzone_retract": dz,
            "coulomb": 0.0, "stiction": 0.0, "delay": float(np.round(c["delay"])), "gain_extend": 1.0,
            "gain_retract": 1.0}


def _linear_perturbation(cfg: Config, vals: list, companion: bool):
    """``(Perturbation, PerturbationStatic)`` of the linear plant, scenario ``i`` perturbed by
    ``vals[i]`` (:func:`_pert_values`), with the config's end stops."""
    pert, ps = perturbation_of({k: np.array([v[k] for v in vals]) for k in vals[0]}, len(vals), cfg.plant.stroke_mm)
    return pert, dataclasses.replace(ps, companion=companion, end_stops=cfg.perturbations.end_stops)


def _companion(cfg: Config) -> bool:
    from ngmpc_jax.model import plant_from_config
    from ngmpc_jax.perturbations import is_companion

    plant = plant_from_config(cfg.plant)
    return is_companion(np.asarray(plant.Ap), np.asarray(plant.Bp))


def proposed_ranges(fitted: dict, space: tuple = FIT_FAMILIES) -> dict:
    """``[perturbations]`` distributions (as TOML tables) covering the values fitted per experiment,
    each reaching :data:`RANGE_MARGIN` of the span (or of the value, for one experiment) beyond them,
    within the ranges searched; the delay as a choice of the whole samples seen, equally likely."""
    out = {}
    vals = list(fitted.values())
    dz_hi = dict((n, hi) for n, _, hi, _ in space)["deadzone"]
    bounds = {"gain": (1e-3, math.inf), "deadzone_extend": (0.0, dz_hi), "deadzone_retract": (0.0, dz_hi)}
    for fam in ("gain", "deadzone_extend", "deadzone_retract"):
        v = np.array([x[fam] for x in vals], np.float64)
        lo, hi = float(v.min()), float(v.max())
        pad = RANGE_MARGIN * ((hi - lo) or abs(hi) or 1.0)
        b_lo, b_hi = bounds[fam]
        out[fam] = {"dist": "uniform", "low": max(b_lo, lo - pad), "high": min(b_hi, hi + pad)}
    seen = sorted({int(x["delay"]) for x in vals})
    out["delay"] = {"dist": "choice", "values": [float(d) for d in seen], "p": [1.0 / len(seen)] * len(seen)}
    for fam in ("gain_extend", "gain_retract"):   # the fitted gain is each move's own
        out[fam] = {"dist": "fixed", "value": 1.0}
    for fam in ("coulomb", "stiction"):           # carried by the dead-zone (FIT_FAMILIES)
        out[fam] = {"dist": "fixed", "value": 0.0}
    return out


def _perturbations(cfg, ex, controller, params, rng, n_random, rounds, chunk, say):
    companion = _companion(cfg)
    fitted, n_eval, space = {}, 0, fit_space(cfg)
    for e, name in enumerate(ex.names):
        one = dataclasses.replace(ex, names=(name,), start=ex.start[e:e + 1], ref=ex.ref[e:e + 1],
                                  length=ex.length[e:e + 1], y=ex.y[e:e + 1], mask=ex.mask[e:e + 1])

        def score(cands, one=one):
            pert = _linear_perturbation(cfg, [_pert_values(c, cfg.mpc.u_max) for c in cands], companion)
            return trajectory_mse(cfg, one, controller, params, len(cands), perturbation=pert)[:, 0]

        # each whole-sample delay in turn (a discrete coordinate defeats the local search), (drive, dead-zone) searched
        per = max(8, n_random // (MAX_DELAY + 1))
        say(f"experiment {name} ({e + 1}/{len(ex.names)}): delays 0-{MAX_DELAY}, each {per + 1} random "
            f"(drive, dead-zone) pairs, then {rounds} rounds of {chunk}")
        best, best_score = None, math.inf
        for delay in range(MAX_DELAY + 1):
            def score_d(cs, delay=delay, score=score):
                return _chunked(score, [dict(c, delay=float(delay)) for c in cs], chunk)

            c, sc, n = local_search(score_d, space[:2], [{"drive": 1.0, "deadzone": 0.0}], rng, n_random=per,
                                    rounds=rounds, per_round=chunk, elite=6, spread=0.35, log=lambda m: None)
            n_eval += n
            if sc < best_score:
                best, best_score = dict(c, delay=float(delay)), sc
        fitted[name] = _pert_values(best, cfg.mpc.u_max)
        # at the edge of what was searched (a dead-zone of 0 is a plant without one, not an edge)
        at = [n for n, lo, hi, _ in space if n != "delay" and (hi - best[n] <= 0.01 * (hi - lo) or (
              n == "drive" and best[n] - lo <= 0.01 * (hi - lo)))]
        if at:
            say(f"warning: experiment {name}: {', '.join(at)} fitted at the edge of its range ({best}); the log may "
                "not be of a plant like this model")
    ranges = proposed_ranges(fitted, space)
    cal = replace(cfg, {f"perturbations.{k}": v for k, v in ranges.items()})
    return cal, fitted, space, ranges, n_eval


def calibrate_trajectories(cfg: Config, logged: dict, *, controller: str = "ng-cmpc", params=None,
                           source: str = "the log", n_random: int = 256, rounds: int = 8, chunk: int = 32,
                           seed: int = 0, log=None) -> TrajectoryCalibration:
    """The fit of the module docstring (``plant.kind`` decides what is fitted)."""
    from ngmpc_jax import controllers as registry
    from ngmpc_jax.metrics import move_metrics

    say = log or (lambda msg: None)
    ex = experiments_of(cfg, logged, source)
    params = registry.get(controller).params(cfg) if params is None else params
    rng = np.random.default_rng(seed)
    physics = cfg.plant.kind == "physics"
    fit = _physics if physics else _perturbations
    before = _simulated(cfg, ex, controller, params, None if physics else {})
    cal, values, space, ranges, n_eval = fit(cfg, ex, controller, params, rng, n_random, rounds, chunk, say)
    say("simulating every experiment on the calibrated config")
    after = _simulated(cal, ex, controller, params, None if physics else values)
    Ts, band = cfg.plant.Ts, cfg.experiment.settling_band
    rows = []
    for e, (name, cols) in enumerate(logged.items()):
        n = int(ex.length[e])
        y0, r = float(ex.start[e]), float(ex.ref[e])
        rows.append({"experiment": name, "start_mm": y0, "distance_mm": r - y0, "t": cols["time_s"], "r": cols["r_mm"],
                     "y": cols["y_mm"], "y_before": before[1][e, :n], "y_after": after[1][e, :n],
                     "measured": move_metrics(cols["y_mm"], cols["u_pwm"], r, y0, Ts, band),
                     "simulated": move_metrics(after[1][e, :n], after[2][e, :n], r, y0, Ts, band)})
    return TrajectoryCalibration(cal, "physics_plant" if physics else "perturbations", controller, source, ex.names,
                                 np.sqrt(before[0]), np.sqrt(after[0]), values, space, ranges, n_eval, rows)


def _simulated(cfg: Config, ex: _Experiments, controller: str, params, fitted):
    """``(mse, ys, us)``, each with the experiment axis first: the config's physics plant
    (``fitted`` None), or the linear plant with experiment ``e`` perturbed by ``fitted[name_e]``
    (``{}``: nominal)."""
    if fitted is None:   # the config's own physics plant, friction and dead volumes as it gives them
        out = trajectory_mse(cfg, ex, controller, params, 1, trajectories=True,
                             plants=candidate_plants(cfg, [{}], len(ex.names), friction=cfg.physics_plant.friction))
    elif not fitted:
        out = trajectory_mse(cfg, ex, controller, params, 1, trajectories=True)
    else:
        # one candidate, experiment e with its own perturbation: scenario e of the rollout
        pert = _linear_perturbation(cfg, [fitted[n] for n in ex.names], _companion(cfg))
        out = trajectory_mse(cfg, ex, controller, params, 1, trajectories=True, perturbation=pert)
    return tuple(a[0] for a in out)


# ---------------------------------------------------------------------------------------------
# Outputs
# ---------------------------------------------------------------------------------------------

def calibration_md(cal: TrajectoryCalibration) -> str:
    from ngmpc_jax.metrics import METRIC_NAMES

    f = lambda v: "never" if v is None or not math.isfinite(v) else f"{v:.3f}"  # noqa: E731
    what = ("`[physics_plant]`" if cal.fitted == "physics_plant"
            else "the `[perturbations]` ranges (per experiment, on the linear model)")
    L = [f"# {what} calibrated to {cal.source}", "",
         f"{len(cal.names)} experiment(s) run on the rig by {cal.controller}, simulated with the same gains from rest "
         f"at each measured start; {cal.evaluated} candidates evaluated. The fit minimises the mean-square "
         "position error between the measured and the simulated trajectory.", "",
         "| experiment | start [mm] | move [mm] | RMS error before [mm] | after [mm] |", "|---|---|---|---|---|"]
    for i, e in enumerate(cal.experiments):
        L.append(f"| {e['experiment']} | {e['start_mm']:g} | {e['distance_mm']:+g} | {cal.rms_before[i]:.4f} | "
                 f"{cal.rms_after[i]:.4f} |")
    sim_on = ("on the calibrated config" if cal.fitted == "physics_plant"
              else "with each experiment's own fitted values (the calibrated config's ranges cover them)")
    L += ["", f"## Step metrics, measured and simulated {sim_on}", "",
          "| experiment | " + " | ".join(METRIC_NAMES) + " |", "|---" * (len(METRIC_NAMES) + 1) + "|"]
    for e in cal.experiments:
        L.append(f"| {e['experiment']} | " + " | ".join(f"{f(e['measured'][k])} / {f(e['simulated'][k])}"
                                                        for k in METRIC_NAMES) + " |")
    L += ["", "(measured / simulated; metrics of each move in its own direction, as `ngmpc compare`.)", ""]
    if cal.fitted == "physics_plant":
        L += ["## Parameters", "", "| parameter | value | range searched |", "|---|---|---|"]
        L += [f"| {n} | {cal.values[n]:.4g} | {lo:g} - {hi:g} |" for n, lo, hi, _ in cal.space]
    else:
        fams = ("gain", "deadzone_extend", "delay")
        L += ["## Fitted per experiment", "", "| experiment | " + " | ".join(fams) + " |", "|---" * (len(fams) + 1) + "|"]
        L += [f"| {n} | " + " | ".join(f"{v[k]:.4g}" for k in fams) + " |" for n, v in cal.values.items()]
        L += ["", "(one dead-zone on both sides, which also carries the Coulomb loss and stiction: a step log "
              "cannot tell them apart; searched: " + ", ".join(f"{n} {lo:g}-{hi:g}" for n, lo, hi, _
                                                                      in cal.space) + ")", "",
              "## Proposed `[perturbations]` (in calibrated.toml)", ""]
        L += [f"- `{k} = {_toml_table(v)}`" for k, v in cal.ranges.items()]
    return "\n".join(L) + "\n"


def _toml_table(v: dict) -> str:
    """A TOML inline table that loads back to the same values (numbers in full)."""
    def val(x):
        return "[" + ", ".join(repr(float(y)) for y in x) + "]" if isinstance(x, list) else (
            f'"{x}"' if isinstance(x, str) else repr(float(x)))
    return "{" + ", ".join(f"{k} = {val(x)}" for k, x in v.items()) + "}"


def write_outputs(folder, cal: TrajectoryCalibration) -> None:
    from pathlib import Path

    from ngmpc_jax.compare import _file_part
    from ngmpc_jax.config import config_like_source
    from ngmpc_jax.io import write_json
    from ngmpc_jax.plotting import plot_calibration_trajectory

    folder = Path(folder)
    what = "[physics_plant]" if cal.fitted == "physics_plant" else "[perturbations] ranges"
    head = (f"# {Path(cal.cfg.source).name} with {what} fitted by `ngmpc calibrate` to the step log {cal.source}\n"
            "# (calibration.md: every experiment's trajectory error before and after).\n\n")
    (folder / "calibrated.toml").write_text(config_like_source(cal.cfg, head, note=f"fitted by ngmpc calibrate to "
                                                                                   f"{Path(cal.source).name}"))
    (folder / "calibration.md").write_text(calibration_md(cal))
    write_json(folder / "calibration.json", {
        "config": cal.cfg.source, "measured": cal.source, "fitted": cal.fitted, "controller": cal.controller,
        "evaluated": cal.evaluated, "values": cal.values, "ranges": cal.ranges,
        "experiments": [{"experiment": e["experiment"], "start_mm": e["start_mm"], "distance_mm": e["distance_mm"],
                         "y_rms_before_mm": float(cal.rms_before[i]), "y_rms_after_mm": float(cal.rms_after[i]),
                         "measured": {k: _num(v) for k, v in e["measured"].items()},
                         "simulated": {k: _num(v) for k, v in e["simulated"].items()}}
                        for i, e in enumerate(cal.experiments)]})
    for i, e in enumerate(cal.experiments):
        plot_calibration_trajectory(folder / f"calibration_{_file_part(e['experiment'])}.png", e["t"], e["r"], e["y"],
                                    e["y_before"], e["y_after"],
                                    f"{e['experiment']}: {e['distance_mm']:+g} mm from {e['start_mm']:g} mm; RMS "
                                    f"error {cal.rms_before[i]:.3g} -> {cal.rms_after[i]:.3g} mm")


def _num(v):
    v = float(v)
    return v if math.isfinite(v) else None


def summary_line(cal: TrajectoryCalibration, out_dir: str) -> str:
    what = "[physics_plant]" if cal.fitted == "physics_plant" else "[perturbations] ranges"
    return (f"calibrated {what} to {len(cal.names)} logged experiment(s) of {cal.source}: RMS position error "
            f"{float(np.max(cal.rms_before)):.3g} -> {float(np.max(cal.rms_after)):.3g} mm (worst experiment; "
            f"{cal.evaluated} candidates); wrote {out_dir}/calibrated.toml, calibration.md, calibration.json, "
            "calibration_<experiment>.png")

