"""``ngmpc calibrate``: fit the physics plant's uncertain parameters to measured step responses.

The measured responses are a table in the format of the paper's Table 2 (:func:`load_measured`:
``distance_mm, controller, t_r_s, t_s_s, overshoot_pct, e_ss_mm``; by default the paper's own,
``ngmpc_jax/data/paper_table2.csv``). The search (:func:`calibrate`):

1. **Physics parameters** (:data:`SPACE`): valve conductance, Coulomb friction, static/Coulomb ratio,
   Stribeck velocity, viscous friction, valve opening delay, moving mass and the chambers' dead
   volume. Each candidate plant runs CMPC and NG-CMPC (the config's gains, designed on the config's
   ``[plant]``: the model the controller knows, as on the rig) at every measured distance with a friction
   that can stick (the config's LuGre, else exact stick/slip), the candidates batched in one rollout. The score (:func:`physics_score`)
   is a sum of squared errors, each divided by its tolerance (:data:`TOLERANCE`: 10 % on CMPC's
   ``t_r``/``t_s``, 15 % on NG-CMPC's, 0.05 mm on ``e_ss``, 1 % on overshoot) plus a hinge on the
   peak-to-peak over the last second above the hunting limit (0.5 mm). Random candidates (log-uniform
   over the ranges), then rounds of log-normal refinement around the best few with a shrinking
   spread.
2. **The baselines' parameters**, which the paper does not give: PI's ``kp``, ``ki`` and PFC-O's
   closed-loop response time, fitted on the calibrated plant to their own cells (same score).

Everything is float64; the plant's friction can stick (LuGre or exact, never the tanh). :func:`write_outputs` writes
``calibrated.toml`` (the config with the fitted ``[physics_plant]``, ``[pi]`` and ``[pfc_o]``) and
``calibration.md`` (every cell simulated against measured, the parameters with their ranges, and
the identified model of the calibrated plant).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ngmpc_jax.config import Config, ConfigError

__all__ = ["SPACE", "TOLERANCE", "evaluate", "local_search", "candidate_plants", "space_point", "physics_score",
           "calibrate", "PhysicsCalibration", "candidate_config", "final_value_metrics", "identify_candidates",
           "velocity_gain", "LABELS", "NAMES"]

# (name, low, high, log scale). "static_ratio" is static_N / coulomb_N, "dead_volume_cm3" both chambers'.
SPACE = (("conductance_dm3_s_bar", 0.02, 0.4, True), ("coulomb_N", 0.5, 60.0, True), ("static_ratio", 1.0, 1.6, False),
         ("stribeck_velocity_mm_s", 1.0, 30.0, True), ("viscous_N_s_m", 1.0, 3000.0, True),
         ("valve_delay_ms", 0.2, 6.0, False), ("moving_mass_kg", 0.5, 5.0, True), ("dead_volume_cm3", 2.0, 60.0, True),
         ("exhaust_ratio", 0.3, 4.0, True))
LUGRE_SPACE = (("bristle_stiffness_N_mm", 10.0, 2000.0, True), ("bristle_damping_N_s_m", 10.0, 3000.0, True))


def space_of(cfg: Config) -> tuple:
    """:data:`SPACE`, with the bristles' stiffness and damping for LuGre friction."""
    return SPACE + (LUGRE_SPACE if cfg.physics_plant.friction == "lugre" else ())


# PFC-O has no integral action: on the rig it stopped 2-5 mm short, yet its t_s (0.67 s at 50 mm) is that of a
# response settling into 2 % of its own final value (MATLAB stepinfo's convention), not of the reference's band,
# which a 5.14 mm error at 50 mm never enters. Its t_r, t_s and overshoot are compared that way.
FINAL_VALUE_METRICS = ("pfc-o",)
BASELINE_SPACE = {"pi": (("kp", 0.5, 60.0, True), ("ki", 0.05, 60.0, True)),
                  "pfc-o": (("clrt_s", 0.05, 3.0, True),)}
# Tolerances of the score's terms (the targets of issue 17).
TOLERANCE = {"cmpc": 0.10, "ng-cmpc": 0.15, "pfc-o": 0.15, "pi": 0.15, "e_ss_mm": 0.05, "overshoot_pct": 1.0}
# The paper's identification of the rig (section 3, eq. 1): ARX(3) fit 91.09 %, poles 0.9992, 0.6811, 0.1887 and
# Cp = 0.0016: a velocity gain Cp / ((1 - 0.6811) (1 - 0.1887)) = 0.00618 mm per sample per PWM count. The rig's
# identified model is a measurement too: each candidate is identified as `ngmpc identify` does and scored on it.
PAPER_IDENTIFICATION = {"fit_pct": 91.09, "dominant_pole": 0.9992, "velocity_gain": 0.0016 / ((1 - 0.6811) * (1 - 0.1887))}
IDENT_TOLERANCE = {"fit_pct": 5.0, "dominant_pole": 0.0005}
LABELS = {"CMPC": "cmpc", "NG-CMPC": "ng-cmpc", "PFC-O": "pfc-o", "PI": "pi"}
NAMES = {v: k for k, v in LABELS.items()}
METRICS = (("t_r_s", "rise_time_s"), ("t_s_s", "settling_time_s"), ("overshoot_pct", "overshoot_pct"),
           ("e_ss_mm", "steady_state_error_mm"), ("peak_to_peak_mm", "peak_to_peak_mm"))


# ---------------------------------------------------------------------------------------------
# Candidates and their closed loops
# ---------------------------------------------------------------------------------------------

def candidate_fields(values: dict) -> dict:
    """The ``[physics_plant]`` fields of a point of :data:`SPACE`."""
    kw = {k: float(v) for k, v in values.items() if k not in ("static_ratio", "dead_volume_cm3")}
    if "static_ratio" in values:
        kw["static_N"] = float(values["coulomb_N"] * values["static_ratio"])
    if "dead_volume_cm3" in values:
        kw["dead_volume_1_cm3"] = kw["dead_volume_2_cm3"] = float(values["dead_volume_cm3"])
    return kw


def space_point(cfg: Config) -> dict:
    """The config's ``[physics_plant]`` as a point of :data:`SPACE`."""
    pc = cfg.physics_plant
    return {"conductance_dm3_s_bar": pc.conductance_dm3_s_bar, "coulomb_N": pc.coulomb_N,
            "static_ratio": pc.static_N / pc.coulomb_N if pc.coulomb_N > 0 else 1.0,
            "stribeck_velocity_mm_s": pc.stribeck_velocity_mm_s, "viscous_N_s_m": pc.viscous_N_s_m,
            "valve_delay_ms": pc.valve_delay_ms, "moving_mass_kg": pc.moving_mass_kg,
            "dead_volume_cm3": 0.5 * (pc.dead_volume_1_cm3 + pc.dead_volume_2_cm3), "exhaust_ratio": pc.exhaust_ratio,
            "bristle_stiffness_N_mm": pc.bristle_stiffness_N_mm, "bristle_damping_N_s_m": pc.bristle_damping_N_s_m}


def candidate_plants(cfg: Config, cands: list, n_dist: int, friction: str | None = None):
    """The physics plants of ``cands`` (points of :data:`SPACE`; ``{}``: the config's own), each
    repeated ``n_dist`` times, with ``friction`` (default: one that can stick, the config's LuGre
    or else exact stick/slip)."""
    import jax
    import jax.numpy as jnp

    from ngmpc_jax.physics import physics_plant

    fr = friction or ("lugre" if cfg.physics_plant.friction == "lugre" else "exact")  # a plant that can stick
    pcs = [dataclasses.replace(cfg.physics_plant, friction=fr, **candidate_fields(c)) for c in cands]
    pps = [physics_plant(pc, stroke_mm=cfg.plant.stroke_mm, supply_pressure_MPa=cfg.plant.supply_pressure_MPa,
                         Ts=cfg.plant.Ts) for pc in pcs]
    return jax.tree.map(lambda *xs: jnp.repeat(jnp.stack([jnp.asarray(x, jnp.float64) for x in xs]), n_dist), *pps)


def evaluate(cfg: Config, cands: list, controllers=("cmpc", "ng-cmpc"), distances=(50.0, 100.0, 150.0), *,
             params=None, chunk: int = 32) -> dict:
    """``{controller: {metric: (n_cand, n_dist) array}}`` of the config's controllers (or ``params[c]``,
    a list of one parameter set per candidate) on each candidate physics plant (a point of
    :data:`SPACE`; one plant for all with ``params``), metrics of :data:`METRICS`."""
    import jax
    import jax.numpy as jnp

    from ngmpc_jax import controllers as registry
    from ngmpc_jax.closed_loop import rollout
    from ngmpc_jax.loop import LoopSpec
    from ngmpc_jax.model import plant_from_config

    D = np.asarray(distances, np.float64)
    n = len(cands) if params is None else len(next(iter(params.values())))
    design = plant_from_config(cfg.plant)
    out = {}
    for name in controllers:
        ctrl = registry.get(name)
        spec = LoopSpec.from_config(cfg, ctrl, dtype="float64")
        final = name in FINAL_VALUE_METRICS
        if final:
            spec = spec.replace(trajectories=True)
        acc = {m: [] for _, m in METRICS}
        for s in range(0, n, chunk):
            idx = [min(i, n - 1) for i in range(s, s + chunk)]  # a full chunk: one compiled shape
            if params is None:
                pp, p = candidate_plants(cfg, [cands[i] for i in idx], D.size), ctrl.params(cfg)
            else:
                pp = candidate_plants(cfg, cands[:1], 1)
                pp = jax.tree.map(lambda x: x[0], pp)
                ps = [params[name][i] for i in idx]
                p = jax.tree.map(lambda *xs: jnp.repeat(jnp.stack([jnp.asarray(x, jnp.float64) for x in xs]), D.size,
                                                        axis=0), *ps)
            res = rollout(spec, p, np.tile(D, len(idx)), pp, design)
            m = res.metrics
            k = min(chunk, n - s)
            if final:
                m = final_value_metrics(np.asarray(res.ys, np.float64), np.asarray(m.peak_to_peak_mm), cfg,
                                        refs=np.tile(D, len(idx)))
            for _, attr in METRICS:
                acc[attr].append(np.asarray(getattr(m, attr), np.float64).reshape(len(idx), D.size)[:k])
        out[name] = {key: np.concatenate(acc[attr]) for key, attr in METRICS}
    return out


@dataclasses.dataclass
class _Metrics:
    rise_time_s: np.ndarray
    settling_time_s: np.ndarray
    overshoot_pct: np.ndarray
    steady_state_error_mm: np.ndarray
    peak_to_peak_mm: np.ndarray


def final_value_metrics(ys: np.ndarray, p2p, cfg: Config, refs=None) -> _Metrics:
    """Step metrics of ``ys`` (``(B, T)`` mm, moves from 0) relative to each response's final value
    (the mean over the last second), as MATLAB's ``stepinfo``: ``t_r`` from 10 % to 90 % of it,
    ``t_s`` the time after the last sample outside its +-2 % band, overshoot above it; ``e_ss``
    against the reference ``refs`` (default: the experiment's distances, tiled)."""
    Ts, band = cfg.plant.Ts, cfg.experiment.settling_band
    B, T = ys.shape
    n = max(1, int(round(1.0 / Ts)))
    yf = ys[:, -n:].mean(axis=1)
    if refs is None:
        D = np.asarray(sorted(cfg.experiment.distances_mm), np.float64)
        refs = np.tile(D, B // D.size + 1)[:B]
    t = np.arange(T) * Ts

    def crossing(y, level):
        k = np.flatnonzero(y >= level)
        if k.size == 0:
            return np.nan
        k = int(k[0])
        if k == 0:
            return 0.0
        return t[k - 1] + Ts * (level - y[k - 1]) / (y[k] - y[k - 1])

    tr, ts, os_ = (np.empty(B) for _ in range(3))
    for i in range(B):
        y, f = ys[i], yf[i]
        tr[i] = crossing(y, 0.9 * f) - crossing(y, 0.1 * f) if f > 0 else np.nan
        out = np.flatnonzero(np.abs(y - f) > band * abs(f))
        ts[i] = 0.0 if out.size == 0 else (np.nan if out[-1] == T - 1 else t[out[-1] + 1])
        os_[i] = max(0.0, (y.max() - f) / f * 100.0) if f > 0 else np.nan
    ess = np.abs(ys[:, -n:] - np.asarray(refs)[:, None]).mean(axis=1)
    return _Metrics(tr, ts, os_, ess, np.asarray(p2p, np.float64))


def velocity_gain(Ap, Cp) -> float:
    """``Cp[0] / prod(1 - p)`` over the poles ``p`` of ``Ap`` but the one nearest 1: the model's
    speed (mm per sample) per PWM count once its fast modes have settled."""
    p = np.linalg.eigvals(np.asarray(Ap, np.float64))
    p = np.delete(p, int(np.argmin(np.abs(p - 1.0))))
    return float(np.real(np.asarray(Cp, np.float64).ravel()[0] / np.prod(1.0 - p)))


def identify_candidates(cfg: Config, cands: list, chunk: int = 32) -> dict:
    """``{fit_pct, dominant_pole, velocity_gain}`` (each ``(n_cand,)``) of the ARX(3) model identified
    on each candidate plant as ``ngmpc identify`` does (seed 0, 2000 samples), the excitations batched."""
    import jax

    from ngmpc_jax.identification import (Excitation, _excite_scan, arx_companion, estimated_initial_response,
                                          fit_arx, nrmse_fit, simulate_arx)
    import jax.numpy as jnp

    ex = Excitation.for_stroke(cfg.plant.stroke_mm)
    rng = np.random.default_rng(np.random.SeedSequence([ex.seed, 9]))  # identification.excite's draws
    n = ex.samples
    amp = jnp.asarray(rng.uniform(*ex.amplitude, n))
    length = jnp.asarray(np.maximum(1, np.round(rng.uniform(*ex.length_s, n) / cfg.plant.Ts)).astype(np.int32))
    coin = jnp.asarray(rng.uniform(size=n))
    rest = jnp.asarray(rng.uniform(size=n) < ex.rest_probability)
    run = jax.jit(jax.vmap(lambda p: _excite_scan(p, amp, length, coin, rest, float(ex.low_mm), float(ex.high_mm))))
    out = {"fit_pct": [], "dominant_pole": [], "velocity_gain": []}
    N = len(cands)
    for s in range(0, N, chunk):
        idx = [min(i, N - 1) for i in range(s, s + chunk)]
        us, ys = (np.asarray(a, np.float64) for a in run(candidate_plants(cfg, [cands[i] for i in idx], 1)))
        for i in range(min(chunk, N - s)):
            u, y = us[i], ys[i]
            if not np.all(np.isfinite(y)):
                out["fit_pct"].append(0.0)
                out["dominant_pole"].append(2.0)
                out["velocity_gain"].append(np.nan)
                continue
            a, b = fit_arx(u, y, 3, 1, 3)
            Ap, _, Cp = arx_companion(a, b, 3)
            y_sim = estimated_initial_response(Ap, Cp, y, simulate_arx(a, b, 3, u))
            out["fit_pct"].append(nrmse_fit(y, y_sim))
            out["dominant_pole"].append(float(np.max(np.abs(np.linalg.eigvals(Ap)))))
            out["velocity_gain"].append(velocity_gain(Ap, Cp))
    return {k: np.asarray(v, np.float64) for k, v in out.items()}


def identification_errors(idf: dict) -> np.ndarray:
    """``(n_cand, 2)`` normalised errors: the fit's shortfall below the paper's and a dominant pole
    above the paper's 0.9992. (The velocity gain is reported, not scored: the rig's own closed loop is
    slower than its eq. (1) predicts, docs/physics-plant.md.)"""
    P, T = PAPER_IDENTIFICATION, IDENT_TOLERANCE
    fit = np.maximum(P["fit_pct"] - idf["fit_pct"], 0.0) / T["fit_pct"]
    pole = np.maximum(idf["dominant_pole"] - P["dominant_pole"], 0.0) / T["dominant_pole"]
    return np.stack([fit, pole], axis=1)


# ---------------------------------------------------------------------------------------------
# Score
# ---------------------------------------------------------------------------------------------

def cell_errors(sim: dict, meas: dict, name: str, distances, duration_s: float, hunting_mm: float) -> np.ndarray:
    """``(n_cand, n_terms)`` normalised errors of one controller's cells (see the module docstring)."""
    terms = []
    tol_t = TOLERANCE[name]
    for j, d in enumerate(distances):
        m = meas[name].get(float(d))
        if m is None:
            continue
        for key in ("t_r_s", "t_s_s"):
            if m[key] is not None:
                x = np.where(np.isfinite(sim[key][:, j]), sim[key][:, j], duration_s)
                terms.append((x - m[key]) / (m[key] * tol_t))
        if m["overshoot_pct"] is not None:
            terms.append((np.nan_to_num(sim["overshoot_pct"][:, j], nan=100.0) - m["overshoot_pct"])
                         / TOLERANCE["overshoot_pct"])
        if m["e_ss_mm"] is not None:
            terms.append((np.nan_to_num(sim["e_ss_mm"][:, j], nan=100.0) - m["e_ss_mm"]) / TOLERANCE["e_ss_mm"]
                         * (0.2 if name in ("pfc-o",) else 1.0))  # PFC-O's e_ss: mm, not hundredths of one
        # a measured response that settled (finite t_s) did not hunt
        if m["t_s_s"] is not None:
            terms.append(np.maximum(np.nan_to_num(sim["peak_to_peak_mm"][:, j], nan=100.0) - hunting_mm, 0.0)
                         / hunting_mm * 3.0)
    return np.stack(terms, axis=1)


def physics_score(sim: dict, meas: dict, distances, duration_s: float, hunting_mm: float,
                  weights=None) -> np.ndarray:
    weights = weights or {"cmpc": 1.0, "ng-cmpc": 0.5}
    total = 0.0
    for name, w in weights.items():
        if name in sim and name in meas:
            e = cell_errors(sim[name], meas, name, distances, duration_s, hunting_mm)
            total = total + w * np.sum(e * e, axis=1)
    return np.asarray(total, np.float64)


# ---------------------------------------------------------------------------------------------
# Search
# ---------------------------------------------------------------------------------------------

def _draw(rng, space, n):
    out = []
    for _ in range(n):
        c = {}
        for name, lo, hi, log in space:
            c[name] = float(np.exp(rng.uniform(np.log(lo), np.log(hi))) if log else rng.uniform(lo, hi))
        out.append(c)
    return out


def _around(rng, space, base: dict, spread: float):
    c = {}
    for name, lo, hi, log in space:
        x = base[name]
        if log:
            x = x * np.exp(spread * rng.standard_normal())
        else:
            x = x + spread * (hi - lo) * 0.5 * rng.standard_normal()
        c[name] = float(np.clip(x, lo, hi))
    return c


def local_search(score_fn, space, start: list, rng, *, n_random: int, rounds: int, per_round: int, elite: int,
            spread: float, log):
    def score_of(cs):  # a candidate whose score is not finite (a plant that never moved: nan fit) loses
        sc = np.asarray(score_fn(cs), np.float64)
        return list(np.where(np.isfinite(sc), sc, np.inf))

    cands = list(start) + _draw(rng, space, n_random)
    scores = score_of(cands)
    for k in range(rounds):
        order = np.argsort(scores)
        best = [cands[i] for i in order[:elite]]
        s = spread * (0.7 ** k)
        new = [_around(rng, space, best[i % elite], s) for i in range(per_round)]
        cands += new
        scores += score_of(new)
        log(f"round {k + 1}/{rounds}: best score {min(scores):.3f} ({len(cands)} candidates)")
    i = int(np.argmin(scores))
    return cands[i], float(scores[i]), len(cands)


@dataclasses.dataclass
class PhysicsCalibration:
    cfg: Config                      # the calibrated config (physics_plant, pi, pfc_o fitted)
    values: dict                     # the point of SPACE found
    baselines: dict                  # {"pi": {kp, ki}, "pfc-o": {clrt_s}}
    score: float
    evaluated: int
    measured: dict
    measured_source: str
    rows: list                       # per cell: controller, distance, metric, simulated, measured
    identified: dict | None          # summary of the calibrated plant's identified ARX(3) model


def candidate_config(cfg: Config, values: dict, baselines: dict | None = None) -> Config:
    pc = dataclasses.replace(cfg.physics_plant, **candidate_fields(values))
    cfg = dataclasses.replace(cfg, physics_plant=pc)
    if baselines:
        if "pi" in baselines:
            cfg = dataclasses.replace(cfg, pi=dataclasses.replace(cfg.pi, **baselines["pi"]))
        if "pfc-o" in baselines:
            cfg = dataclasses.replace(cfg, pfc_o=dataclasses.replace(cfg.pfc_o, **baselines["pfc-o"]))
    return cfg


def calibrate(cfg: Config, measured: dict, *, source: str = "", n_random: int = 192, rounds: int = 8,
              per_round: int = 64, elite: int = 6, spread: float = 0.35, seed: int = 0, identify: bool = True,
              ident_weight: float = 1.0, log=None) -> PhysicsCalibration:
    """The search of the module docstring; the config's ``[physics_plant]`` is the first candidate."""
    say = log or (lambda msg: None)
    if cfg.plant.kind != "physics":
        raise ConfigError("plant.kind must be 'physics' to calibrate [physics_plant] (configs/physics.toml)")
    rng = np.random.default_rng(seed)
    dists = sorted(measured["cmpc"])
    dur, hunt = cfg.experiment.duration_s, cfg.montecarlo.hunting_limit_mm
    names = tuple(c for c in ("cmpc", "ng-cmpc") if c in measured)

    def score(cands):
        total = physics_score(evaluate(cfg, cands, names, dists), measured, dists, dur, hunt)
        if identify:
            e = identification_errors(identify_candidates(cfg, cands))
            total = total + ident_weight * np.sum(e * e, axis=1)
        return total

    say(f"physics parameters: {n_random + 1} random candidates, then {rounds} rounds of {per_round}")
    space = space_of(cfg)
    values, best, n_eval = local_search(score, space, [{k: v for k, v in space_point(cfg).items()
                                                   if k in dict((n, 0) for n, *_ in space)}], rng, n_random=n_random, rounds=rounds,
                                   per_round=per_round, elite=elite, spread=spread, log=say)
    baselines = {}
    for name, space in BASELINE_SPACE.items():
        if name not in measured:
            continue
        say(f"{NAMES[name]}'s parameters on the calibrated plant")
        key = "pi" if name == "pi" else "pfc_o"
        start = {k: float(getattr(getattr(cfg, key), k)) for k, *_ in space}

        def bscore(cands, name=name):
            base = [candidate_config(cfg, values, {name: c}) for c in cands]
            from ngmpc_jax import controllers as registry

            ps = [registry.get(name).params(b) for b in base]
            sim = evaluate(cfg, [values], (name,), dists, params={name: ps})
            return physics_score(sim, measured, dists, dur, hunt, weights={name: 1.0})

        b, _, n_b = local_search(bscore, space, [start], rng, n_random=min(32, n_random), rounds=min(3, rounds),
                            per_round=32, elite=4, spread=0.3, log=say)
        baselines[name] = b
        n_eval += n_b
    cal_cfg = candidate_config(cfg, values, baselines)
    say("simulating every measured cell on the calibrated plant")
    rows = cell_rows(cal_cfg, measured)
    idf = None
    if identify:
        from ngmpc_jax.identification import Excitation, identify as ident
        from ngmpc_jax.scenarios import simulated_plant

        say("identifying ARX(3) on the calibrated plant")
        try:
            idf = ident(simulated_plant(cal_cfg), Excitation.for_stroke(cfg.plant.stroke_mm)).summary()
        except ConfigError as exc:
            idf = {"error": str(exc)}
    return PhysicsCalibration(cal_cfg, values, baselines, best, n_eval, measured, source, rows, idf)


def cell_rows(cfg: Config, measured: dict) -> list:
    """Every measured cell with the calibrated config's simulation (what ``ngmpc simulate`` gives)."""
    from ngmpc_jax.experiment import simulate

    rows = []
    for name, cells in measured.items():
        final = name in FINAL_VALUE_METRICS
        out = simulate(cfg, controller=name, distances_mm=sorted(cells), trajectories=final)
        for r in out["results"]:
            m = cells[float(r["distance_mm"])]
            sim = {"t_r_s": r["rise_time_s"], "t_s_s": r["settling_time_s"], "overshoot_pct": r["overshoot_pct"],
                   "e_ss_mm": r["steady_state_error_mm"]}
            if final:
                fm = final_value_metrics(np.asarray([r["y_mm"]]), [r["peak_to_peak_mm"]], cfg,
                                         refs=[r["distance_mm"]])
                sim.update(t_r_s=fm.rise_time_s[0], t_s_s=fm.settling_time_s[0], overshoot_pct=fm.overshoot_pct[0])
            sim = {k: (None if v is None or not math.isfinite(v) else float(v)) for k, v in sim.items()}
            for key in ("t_r_s", "t_s_s", "overshoot_pct", "e_ss_mm"):
                rows.append({"controller": NAMES[name], "distance_mm": float(r["distance_mm"]), "metric": key,
                             "simulated": sim[key], "measured": m[key], "peak_to_peak_mm": r["peak_to_peak_mm"]})
    return rows
