"""The paper's comparison (Table 2, Figures 6 and 8) in simulation, and its claims checked.

:func:`reproduce` runs CMPC, NG-CMPC, PFC-O and PI on a plant at every distance of
``experiment.distances_mm`` (through :func:`ngmpc_jax.experiment.simulate`, so the numbers
are those of ``ngmpc simulate``) and puts the paper's experimental values beside them
(``data/paper_table2.csv``, copied from the brief's reference folder). :func:`claims`
evaluates every claim of the abstract and section 5 on those numbers.
"""

from __future__ import annotations

import csv
import math
from importlib import resources

import numpy as np

from . import controllers
from .config import Config
from .experiment import simulate

__all__ = ["paper_table2", "reproduce", "claims", "CONTROLLERS", "TABLE2_COLUMNS"]

# Table 2's columns, in the paper's order: registry names (their labels name the rows).
PAPER_CONTROLLERS = ("cmpc", "ng-cmpc", "pfc-o", "pi")
CONTROLLERS = {controllers.get(c).label: c for c in PAPER_CONTROLLERS}
TABLE2_COLUMNS = ("distance_mm", "controller", "plant", "t_r_s", "t_s_s", "overshoot_pct", "e_ss_mm",
                  "paper_t_r_s", "paper_t_s_s", "paper_overshoot_pct", "paper_e_ss_mm")


def paper_table2() -> dict:
    """``{(distance_mm, controller): {t_r_s, t_s_s, overshoot_pct, e_ss_mm}}`` (None where the paper has none)."""
    text = resources.files("ngmpc_jax").joinpath("data/paper_table2.csv").read_text()
    rows = csv.DictReader(line for line in text.splitlines() if not line.startswith("#"))
    out = {}
    for r in rows:
        num = lambda v: float(v) if v.strip() else None  # noqa: E731
        out[(float(r["distance_mm"]), r["controller"])] = {k: num(r[k]) for k in ("t_r_s", "t_s_s", "overshoot_pct",
                                                                                 "e_ss_mm")}
    return out


def reproduce(cfg: Config, plant_name: str = "nominal") -> tuple[list[dict], dict]:
    """Table 2 rows for ``cfg``'s plant, and the trajectories ``{controller: simulate results}``."""
    paper = paper_table2()
    rows, runs = [], {}
    for name, ctrl in CONTROLLERS.items():
        out = simulate(cfg, controller=ctrl, trajectories=True)
        runs[name] = out["results"]
        for r in out["results"]:
            ref = paper.get((r["distance_mm"], name), {})
            rows.append({"distance_mm": r["distance_mm"], "controller": name, "plant": plant_name,
                         "t_r_s": r["rise_time_s"], "t_s_s": r["settling_time_s"], "overshoot_pct": r["overshoot_pct"],
                         "e_ss_mm": r["steady_state_error_mm"], "paper_t_r_s": ref.get("t_r_s"),
                         "paper_t_s_s": ref.get("t_s_s"), "paper_overshoot_pct": ref.get("overshoot_pct"),
                         "paper_e_ss_mm": ref.get("e_ss_mm")})
    rows.sort(key=lambda r: (r["distance_mm"], list(CONTROLLERS).index(r["controller"])))
    return rows, runs


def _get(rows, d, c, key):
    for r in rows:
        if r["distance_mm"] == d and r["controller"] == c:
            return r[key]
    return None


def _lt(a, b) -> bool:
    a = math.inf if a is None else a
    b = math.inf if b is None else b
    return a < b


def claims(rows: list[dict], *, os_tol_pct: float = 0.05, ess_large_mm: float = 1.0) -> list[dict]:
    """Each claim of the paper: the text, whether it holds in ``rows`` (per distance), with numbers.

    "No overshoot" means below ``os_tol_pct`` %; a "large" steady-state error is above ``ess_large_mm``.
    """
    ds = sorted({r["distance_mm"] for r in rows})
    g = lambda d, c, k: _get(rows, d, c, k)  # noqa: E731
    f = lambda v, u="": "never" if v is None else f"{v:.3f}{u}"  # noqa: E731
    out = []

    def add(text, checks):
        holds = [ok for ok, _ in checks]
        out.append({"claim": text, "holds": all(holds), "holds_at": sum(holds), "of": len(holds),
                    "numbers": "; ".join(n for _, n in checks)})

    add("NG-CMPC is faster than CMPC (smaller rise and settling times)",
        [(_lt(g(d, "NG-CMPC", "t_r_s"), g(d, "CMPC", "t_r_s")) and _lt(g(d, "NG-CMPC", "t_s_s"), g(d, "CMPC", "t_s_s")),
          f"{d:g} mm: t_r {f(g(d, 'NG-CMPC', 't_r_s'))} vs {f(g(d, 'CMPC', 't_r_s'))} s, t_s "
          f"{f(g(d, 'NG-CMPC', 't_s_s'))} vs {f(g(d, 'CMPC', 't_s_s'))} s") for d in ds])
    add("NG-CMPC is faster than PFC-O",
        [(_lt(g(d, "NG-CMPC", "t_r_s"), g(d, "PFC-O", "t_r_s")) and _lt(g(d, "NG-CMPC", "t_s_s"), g(d, "PFC-O", "t_s_s")),
          f"{d:g} mm: t_r {f(g(d, 'NG-CMPC', 't_r_s'))} vs {f(g(d, 'PFC-O', 't_r_s'))} s, t_s "
          f"{f(g(d, 'NG-CMPC', 't_s_s'))} vs {f(g(d, 'PFC-O', 't_s_s'))} s") for d in ds])
    add(f"NG-CMPC does not overshoot (below {os_tol_pct:g} %) where CMPC and PI overshoot",
        [(g(d, "NG-CMPC", "overshoot_pct") < os_tol_pct,
          f"{d:g} mm: NG-CMPC {f(g(d, 'NG-CMPC', 'overshoot_pct'), ' %')}, CMPC {f(g(d, 'CMPC', 'overshoot_pct'), ' %')}, "
          f"PI {f(g(d, 'PI', 'overshoot_pct'), ' %')}") for d in ds])
    add("PFC-O does not overshoot either", [(g(d, "PFC-O", "overshoot_pct") < os_tol_pct,
                                             f"{d:g} mm: {f(g(d, 'PFC-O', 'overshoot_pct'), ' %')}") for d in ds])
    add(f"PFC-O leaves a large steady-state error (above {ess_large_mm:g} mm)",
        [(g(d, "PFC-O", "e_ss_mm") > ess_large_mm, f"{d:g} mm: {f(g(d, 'PFC-O', 'e_ss_mm'), ' mm')}") for d in ds])
    add("PI overshoots by more than 20 % and settles slowest",
        [(g(d, "PI", "overshoot_pct") > 20.0 and all(_lt(g(d, c, "t_s_s"), g(d, "PI", "t_s_s"))
                                                  for c in ("CMPC", "NG-CMPC", "PFC-O")),
          f"{d:g} mm: overshoot {f(g(d, 'PI', 'overshoot_pct'), ' %')}, t_s {f(g(d, 'PI', 't_s_s'))} s") for d in ds])
    return out


def perturbed_rows(cfg: Config, pert, pstatic, plant_name: str, runs: dict | None = None) -> list[dict]:
    """Table 2 rows on a perturbed plant (one fixed perturbation, e.g. the calibrated plant). With
    ``runs`` (a dict), also its trajectories as :func:`reproduce` gives them: ``runs[controller]`` is
    a list of ``{distance_mm, y_mm, u_pwm, settling_time_s}`` (for Figure 8 on that plant)."""
    import jax
    import jax.numpy as jnp

    from .closed_loop import rollout
    from .loop import LoopSpec
    from .model import plant_from_config

    paper = paper_table2()
    dist = jnp.asarray(cfg.experiment.distances_mm, jnp.float64)
    B = dist.shape[0]
    pert = jax.tree.map(lambda x: jnp.broadcast_to(x[:1], (B,) + x.shape[1:]), pert)
    plant = plant_from_config(cfg.plant)
    rows = []
    for name, c in CONTROLLERS.items():
        ctrl = controllers.get(c)
        spec = LoopSpec.from_config(cfg, ctrl, dtype="float64")
        if runs is not None:
            spec = spec.replace(trajectories=True)
        res = rollout(spec, ctrl.params(cfg), dist, plant, perturbation=pert, perturbation_static=pstatic)
        m = res.metrics
        if runs is not None:
            ys, us = np.asarray(res.ys, np.float64), np.asarray(res.us, np.float64)
            runs[name] = [{"distance_mm": float(d), "y_mm": ys[i].tolist(), "u_pwm": us[i].tolist(),
                           "settling_time_s": (float(m.settling_time_s[i]) if math.isfinite(float(m.settling_time_s[i]))
                                               else None)} for i, d in enumerate(cfg.experiment.distances_mm)]
        for i, d in enumerate(cfg.experiment.distances_mm):
            val = lambda x: None if not math.isfinite(float(x[i])) else float(x[i])  # noqa: E731
            ref = paper.get((float(d), name), {})
            rows.append({"distance_mm": float(d), "controller": name, "plant": plant_name, "t_r_s": val(m.rise_time_s),
                         "t_s_s": val(m.settling_time_s), "overshoot_pct": val(m.overshoot_pct),
                         "e_ss_mm": val(m.steady_state_error_mm), "paper_t_r_s": ref.get("t_r_s"),
                         "paper_t_s_s": ref.get("t_s_s"), "paper_overshoot_pct": ref.get("overshoot_pct"),
                         "paper_e_ss_mm": ref.get("e_ss_mm")})
    rows.sort(key=lambda r: (r["distance_mm"], list(CONTROLLERS).index(r["controller"])))
    return rows


def calibrated_config(cfg: Config, values: dict) -> dict:
    """``cfg`` as a raw dict with ``[perturbations]`` fixed at the calibrated values (no noise, no quantisers)."""
    from .config import config_to_dict, nominal

    raw = config_to_dict(cfg)
    sec = {"pwm_quantise": False, "end_stops": True}
    for fam, v in values.items():
        sec[fam] = {"dist": "fixed", "value": float(v) if fam != "delay" else int(v)}
    for fam in ("pole_shift", "noise_std_mm", "encoder_mm", "gain_extend"):
        sec[fam] = {"dist": "fixed", "value": float(nominal(fam))}
    raw["perturbations"] = sec
    raw["montecarlo"]["overshoot_limit_pct"] = cfg.montecarlo.overshoot_limit_pct
    return raw
