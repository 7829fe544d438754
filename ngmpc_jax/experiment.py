"""Config-level entry points: what the CLI asks of the library, as plain data.

``design_summary(cfg)`` reports the design of eqs. (9)-(24) and its stability;
``simulate(cfg, ...)`` runs the step experiments of the paper's section 5 and
returns the metrics of :mod:`ngmpc_jax.metrics` per distance.
"""

from __future__ import annotations

from . import _x64  # noqa: F401  (float64 on)

import json
import math

import jax.numpy as jnp
import numpy as np

from . import controllers
from .closed_loop import rollout
from .config import Config, ConfigError
from .design import make_design, params_from_config, static_from_config
from .loop import LoopSpec, experiment_moves, experiment_rows
from .metrics import METRIC_NAMES
from .model import plant_from_config
from .nonlinear_gain import k_nl_max
from .scenarios import simulated_plant
from .stability import closed_loop_matrix, knl_stability_bound, perturbed_loop_stable, spectral_radius

__all__ = ["design_summary", "design_text", "simulate", "simulate_text", "trajectories_csv", "write_simulate_outputs",
           "controller_params", "ENGINES"]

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
             trajectories: bool = False, engine: str = "jax", params=None) -> dict:
    """Run the step experiments; JSON-ready ``{"controller", "results": [...]}``.

    ``controller`` is a name of the registry (:mod:`ngmpc_jax.controllers`).
    ``engine="jax"`` runs the batched rollout; ``engine="realtime"`` runs the NumPy + piqp
    :class:`~ngmpc_jax.realtime.RealtimeController` in a plain loop against a NumPy plant
    (for the controllers that have one). Both report the same metrics.
    """
    ctrl = controllers.get(controller)
    if engine not in ENGINES:
        raise ConfigError(f"--engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    dist = list(cfg.experiment.distances_mm if not distances_mm else distances_mm)
    start = cfg.experiment.start_mm
    for x in dist:
        if not math.isfinite(x) or (not (0.0 < x <= cfg.plant.stroke_mm) if start == 0.0
                                    else (x == 0.0 or not 0.0 <= start + x <= cfg.plant.stroke_mm)):
            raise ConfigError(f"--distance must be in (0, {cfg.plant.stroke_mm:g}] mm (the stroke), got {x:g}"
                              if start == 0.0 else f"--distance must be non-zero with experiment.start_mm + distance "
                              f"inside the stroke [0, {cfg.plant.stroke_mm:g}] mm (start_mm = {start:g}), got {x:g}")
    if engine == "realtime":
        if cfg.plant.kind == "physics":
            raise ConfigError("--engine realtime simulates the identified model only; plant.kind is 'physics'")
        if not ctrl.realtime:
            raise ConfigError(f"--engine realtime runs {', '.join(controllers.names(realtime=True))} only, "
                              f"not {controller}")
        if cfg.experiment.profile:
            raise ConfigError("--engine realtime runs the steps of experiment.distances_mm; experiment.profile is "
                              "set (use --engine jax)")
        return _simulate_realtime(cfg, ctrl, dist, trajectories, params)
    loop = LoopSpec.from_config(cfg, ctrl, trajectories=trajectories)
    if loop.profile:
        return _simulate_profile(cfg, ctrl, loop, params, trajectories)
    refs, start = experiment_moves(cfg, dist)
    res = rollout(loop, ctrl.params(cfg) if params is None else params, jnp.asarray(refs, jnp.float64),
                  simulated_plant(cfg), plant_from_config(cfg.plant), start_mm=start)
    results = []
    for i, r in enumerate(dist):
        row = {"distance_mm": float(r), "start_mm": float(cfg.experiment.start_mm), "reference_mm": float(refs[i])}
        for name in METRIC_NAMES:
            row[name] = _finite_or_none(getattr(res.metrics, name)[i])
        if trajectories:
            row["y_mm"] = np.asarray(res.ys[i], np.float64).tolist()
            row["u_pwm"] = np.asarray(res.us[i], np.float64).tolist()
        results.append(row)
    return {"controller": controller, "results": results}


def _simulate_profile(cfg: Config, ctrl, loop, params, trajectories: bool) -> dict:
    """One experiment of ``experiment.profile``'s steps: a result row per step (the move from the
    reference before it), each with its slice of the trajectory and ``k0``, its first sample."""
    refs, start, _, _ = experiment_rows(cfg)
    res = rollout(loop, ctrl.params(cfg) if params is None else params, jnp.asarray(refs, jnp.float64),
                  simulated_plant(cfg), plant_from_config(cfg.plant), start_mm=start)
    bounds = [k for k, _ in loop.profile] + [loop.steps]
    prev, results = float(cfg.experiment.start_mm), []
    for j, (k0, r) in enumerate(loop.profile):
        row = {"distance_mm": r - prev, "start_mm": prev, "reference_mm": r, "k0": k0, "step_time_s": k0 * loop.Ts}
        for name in METRIC_NAMES:
            row[name] = _finite_or_none(getattr(res.metrics, name)[j])
        if trajectories:
            row["y_mm"] = np.asarray(res.ys[0, k0:bounds[j + 1]], np.float64).tolist()
            row["u_pwm"] = np.asarray(res.us[0, k0:bounds[j + 1]], np.float64).tolist()
        results.append(row)
        prev = r
    return {"controller": ctrl.name, "results": results, "profile": [list(p) for p in cfg.experiment.profile]}


def _simulate_realtime(cfg: Config, ctrl, dist: list, trajectories: bool, params=None) -> dict:
    from .metrics import move_metrics
    from .realtime import RealtimeController, simulate_plant_loop

    plant = plant_from_config(cfg.plant)
    params = ctrl.params(cfg) if params is None else params   # --gains: the gains given, as the jax engine
    static = ctrl.static(cfg)
    rt = RealtimeController.from_design(ctrl.design(params, static, plant, cfg.plant.Ts), params, static)
    results = []
    y0 = float(cfg.experiment.start_mm)
    for d in dist:
        r = y0 + float(d)
        ys, us = simulate_plant_loop(rt, cfg.plant.Ap, cfg.plant.Bp, cfg.plant.Cp, r, cfg.steps, y0_mm=y0)
        m = move_metrics(ys, us, r, y0, cfg.plant.Ts, cfg.experiment.settling_band)
        row = {"distance_mm": float(d), "start_mm": y0, "reference_mm": r, **{k: _finite_or_none(v) for k, v in m.items()}}
        if trajectories:
            row["y_mm"] = ys.tolist()
            row["u_pwm"] = us.tolist()
        results.append(row)
    return {"controller": ctrl.name, "results": results}


def gains_record(cfg: Config, gains_path: str | None = None) -> dict:
    """Which gains ran, for summary.json, metrics.json and plot titles: ``{"file", "kind",
    "sha256"}`` (``kind``: ``"config"`` for the config's own parameters, ``"tuned config"`` or
    ``"gain file"``; ``sha256`` a gain file's own checksum, else of the file's bytes)."""
    import hashlib
    from pathlib import Path

    if gains_path is None:
        path, kind = cfg.source, "config"
    else:
        path, kind = str(gains_path), ("gain file" if str(gains_path).endswith(".json") else "tuned config")
    sha = None
    try:
        raw = Path(path).read_bytes()
        sha = hashlib.sha256(raw).hexdigest()
        if kind == "gain file":
            sha = json.loads(raw).get("sha256", sha)
    except (OSError, ValueError, AttributeError):
        pass
    return {"file": path, "kind": kind, "sha256": sha}


def gains_label(record: dict | None) -> str:
    """``"gains: NAME"`` for plot titles ('' for the config's own)."""
    from pathlib import Path

    if not record or record.get("kind") == "config":
        return ""
    return f"gains: {Path(record['file']).name}"


def controller_params(cfg: Config, controller: str, gains_path: str | None = None):
    """A controller's parameters: the config's, or those of another config ``gains_path`` (a
    tuned.toml, say, or a gains.json of ``ngmpc export``: checked as ``ngmpc verify`` checks it, its
    parameters from the config it records), run with this config's plant, horizons and perturbations."""
    from .config import load_config, parse_config

    ctrl = controllers.get(controller)
    if gains_path is None:
        return ctrl.params(cfg)
    if str(gains_path).endswith(".json"):
        from .gainfile import load

        src = parse_config(load(gains_path)["config"], f"{gains_path} (its config)")
    else:
        src = load_config(gains_path)
    if ctrl.certifiable and len(src.observer.poles) != len(cfg.observer.poles):
        raise ConfigError(f"{gains_path}: {len(src.observer.poles)} observer poles there but "
                          f"{len(cfg.observer.poles)} in {cfg.source}: the gains are for another plant model")
    if ctrl.certifiable:
        # The horizons shape the design and the switches are static settings of this config's loop: they must
        # agree. So must the constraint horizon: gains tuned with n_constrained = 1 (alpha 0.76) and run with 3
        # never start the 150 mm step on configs/physics.toml (the QP moves the effort past the constrained
        # samples; piqp's controller agrees: README, Constraints). An option off in the gains is the same option
        # on at zero width here (deadband_mm and u_comp_pwm are 0 where it is off, and zero widths change no
        # bit), so such gains run as they are.
        show = lambda v: ("true" if v else "false") if isinstance(v, bool) else f"'{v}'"  # noqa: E731
        bad = [(f"mpc.{k}", getattr(src.mpc, k), getattr(cfg.mpc, k), str(getattr(src.mpc, k)))
               for k in ("N", "Np", "n_constrained") if getattr(src.mpc, k) != getattr(cfg.mpc, k)]
        for k in ("deadband", "friction_comp"):
            a, b = getattr(src.anti_hunting, k), getattr(cfg.anti_hunting, k)
            if a not in (b, "off", False):
                bad.append((f"anti_hunting.{k}", show(a), show(b), show(a).replace("'", '"')))
        if bad:
            raise ConfigError(f"{gains_path}: " + ", ".join(f"{k} is {a} there but {b} in {cfg.source}"
                                                           for k, a, b, _ in bad)
                              + " (run with " + " ".join(f"--set {k}={v}" for k, _, _, v in bad) + ")")
    return ctrl.params(src)


# ---------------------------------------------------------------------------------------------
# What `ngmpc design` and `ngmpc simulate` print and write
# ---------------------------------------------------------------------------------------------


def design_text(cfg: Config, s: dict) -> str:
    """The readable form of :func:`design_summary`."""
    fmt = lambda v: ", ".join(f"{x:.6g}" for x in v)  # noqa: E731
    j, rs = s["jury_stable"], s["robust_stability"]
    return "\n".join([
        f"config: {cfg.source}",
        f"augmented eigenvalues (eq. 9): {s['eigenvalues']}",
        f"L(0) = [{fmt(s['L0'])}]   (alpha = {cfg.mpc.alpha:g}, N = {cfg.mpc.N})",
        f"K_mpc = [{fmt(s['K_mpc'])}]   (eq. 24, Np = {cfg.mpc.Np}, R = {cfg.mpc.R:g})",
        f"K_obs = [{fmt(s['K_obs'])}]   (poles {list(cfg.observer.poles)})",
        f"k_nl(e_max) = {s['k_nl_at_e_max']:.4f}   (k = {cfg.nonlinear_gain.k:g}, e_max = {cfg.nonlinear_gain.e_max:g} mm)",
        f"k_nl stability bound = {s['knl_stability_bound']}   (constant k_nl on the error gain; paper: 2.96)",
        f"closed-loop spectral radius: {s['closed_loop_spectral_radius']:.6f} at k_nl = 1, "
        f"{s['closed_loop_spectral_radius_at_k_nl_max']:.6f} at k_nl(e_max)",
        f"Jury test of the nominal loop: {'stable' if j['at_k_nl_1'] else 'UNSTABLE'} at k_nl = 1, "
        f"{'stable' if j['at_k_nl_max'] else 'UNSTABLE'} at k_nl(e_max)",
        f"robust stability over {rs['n_plants']} perturbed linear plants ([perturbations] gain, poles, delay): "
        f"{100 * rs['stable_fraction_at_k_nl_1']:.1f} % stable at k_nl = 1, "
        f"{100 * rs['stable_fraction_at_k_nl_max']:.1f} % at k_nl(e_max); gain margin {rs['gain_margin']}"])


def _fmt_metric(v, unit: str) -> str:
    return "never" if v is None else f"{v:.3f} {unit}"


def simulate_text(out: dict, cfg: Config) -> str:
    """The table ``ngmpc simulate`` prints."""
    lines = [f"{controllers.get(out['controller']).label} on {cfg.source}:",
             f"{'distance':>10} {'rise':>10} {'settling':>10} {'overshoot':>10} {'e_ss':>12} {'max|u|':>8}"]
    for r in out["results"]:
        lines.append(f"{r['distance_mm']:>7g} mm {_fmt_metric(r['rise_time_s'], 's'):>10} "
                     f"{_fmt_metric(r['settling_time_s'], 's'):>10} {r['overshoot_pct']:>8.3f} % "
                     f"{r['steady_state_error_mm']:>9.2e} mm {r['max_abs_u_pwm']:>8.1f}")
    return "\n".join(lines)


def trajectories_csv(out: dict, Ts: float) -> str:
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["distance_mm", "k", "time_s", "r_mm", "y_mm", "u_pwm"])
    for row in out["results"]:
        k0 = row.get("k0", 0)   # a profile's step starts at its own sample
        for k, (y, u) in enumerate(zip(row["y_mm"], row["u_pwm"]), start=k0):
            w.writerow([f"{row['distance_mm']:g}", k, f"{k * Ts:.6g}", f"{row.get('reference_mm', row['distance_mm']):g}",
                        repr(y), repr(u)])
    return buf.getvalue()


def write_simulate_outputs(folder, out: dict, cfg: Config) -> None:
    """``trajectories.csv``, ``metrics.json`` and ``step_responses.png`` of ``ngmpc simulate --out``."""
    from pathlib import Path

    from .io import write_json
    from .plotting import plot_step_responses

    folder = Path(folder)
    (folder / "trajectories.csv").write_text(trajectories_csv(out, cfg.plant.Ts))
    metrics = {"controller": out["controller"], "config": cfg.source, "gains": out.get("gains", gains_record(cfg)),
               "results": [{k: v for k, v in r.items() if k not in ("y_mm", "u_pwm")} for r in out["results"]]}
    write_json(folder / "metrics.json", metrics)
    which = ", ".join(x for x in (Path(cfg.source).name, gains_label(out.get("gains"))) if x)
    plot_step_responses(folder / "step_responses.png", cfg.plant.Ts, out["results"],
                        f"{controllers.get(out['controller']).label} step responses ({which})")
