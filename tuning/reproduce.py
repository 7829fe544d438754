"""``ngmpc reproduce-paper``: the paper's Table 2 and Figures 6 and 8 in simulation, the claims
judged, on the identified model and on a calibrated plant.

:func:`reproduce_paper` tunes PI and PFC-O first (the paper gives no parameters for them;
:mod:`tuning.baseline_tune`), runs the four controllers (:func:`ngmpc_jax.paper.reproduce`),
calibrates the linear plant to the paper's CMPC column (:mod:`tuning.calibrate`) and judges
every claim (:func:`ngmpc_jax.paper.claims`); :func:`write_outputs` writes ``table2.csv``,
``figure6_knl.png``, ``figure8_step_<mm>.png`` (and ``figure8_calibrated_step_<mm>.png`` on the calibrated
plant), ``report.md`` and ``paper_calibrated.toml``.
"""

from __future__ import annotations

import csv
import dataclasses
import io
from pathlib import Path

from ngmpc_jax.config import Config, config_like_source, parse_config
from ngmpc_jax.paper import TABLE2_COLUMNS, calibrated_config, claims, paper_table2, perturbed_rows, reproduce
from ngmpc_jax.plotting import plot_controllers, plot_knl

from .calibrate import Calibration, calibrate, perturbation_of

__all__ = ["Reproduction", "reproduce_paper", "write_outputs", "report_md", "table2_csv", "summary_line"]


@dataclasses.dataclass
class Reproduction:
    cfg: Config                  # with the tuned baselines, if they were tuned
    rows: list                   # Table 2 rows (identified model, then calibrated plant)
    runs: dict                   # label -> simulate results (trajectories) on the identified model / physics plant
    found: list                  # claims on the identified model (or the physics plant)
    calibration: Calibration | None
    calibrated_found: list | None
    tuned: dict                  # kind -> BaselineOutcome (empty with tune_baselines=False)
    calibrated_runs: dict | None = None   # label -> trajectories on the calibrated plant

    @property
    def physics(self) -> bool:
        return self.cfg.plant.kind == "physics"


def reproduce_paper(cfg: Config, *, tune_baselines: bool = True, log=None, progress: bool = False) -> Reproduction:
    """Everything ``ngmpc reproduce-paper`` reports (module docstring). ``log`` gets progress notes;
    ``progress`` shows the baseline tuners' bars."""
    say = log or (lambda msg: None)
    tuned = {}
    if tune_baselines:
        # The paper gives no PI or PFC-O parameters: tune them with NG-CMPC's batch, objective and optimiser.
        from .baseline_tune import tune_baseline

        for kind in ("pi", "pfc-o"):
            say(f"tuning {kind} with NG-CMPC's batch and objective")
            o = tune_baseline(cfg, kind, progress=progress)
            tuned[kind] = o
            cfg = o.tuned_config
    physics = cfg.plant.kind == "physics"
    say("simulating the four controllers at every distance")
    rows, runs = reproduce(cfg, "physics" if physics else "nominal")
    found = claims(rows)
    cal = cal_found = cal_runs = None
    if not physics:  # the calibrated plant is the linear model with fitted perturbations
        say("calibrating the linear plant to the paper's CMPC column")
        cal = calibrate(cfg, log=say)
        pert, ps = perturbation_of(cal.values, 1, cfg.plant.stroke_mm)
        say("simulating the four controllers on the calibrated plant")
        cal_runs = {}
        cal_rows = perturbed_rows(cfg, pert, ps, "calibrated", runs=cal_runs)
        cal_found = claims(cal_rows)
        rows = rows + cal_rows
    say("done; writing the outputs")
    return Reproduction(cfg, rows, runs, found, cal, cal_found, tuned, cal_runs)


def table2_csv(rows: list) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(TABLE2_COLUMNS)
    for r in rows:
        w.writerow(["" if r[c] is None else (repr(r[c]) if isinstance(r[c], float) else r[c]) for c in TABLE2_COLUMNS])
    return buf.getvalue()


def write_outputs(folder, r: Reproduction) -> None:
    folder = Path(folder)
    cfg = r.cfg
    name = Path(cfg.source).name
    (folder / "table2.csv").write_text(table2_csv(r.rows))
    plot_knl(folder / "figure6_knl.png", cfg.nonlinear_gain.k, cfg.nonlinear_gain.e_max,
             f"k_nl(e), k = {cfg.nonlinear_gain.k:g}, e_max = {cfg.nonlinear_gain.e_max:g} mm (Figure 6)")
    for d in cfg.experiment.distances_mm:
        plot_controllers(folder / f"figure8_step_{d:g}.png", cfg.plant.Ts, r.runs, d,
                         f"step to {d:g} mm on the {'physics plant' if r.physics else 'identified model'} "
                         f"({name}; Figure 8)")
        if r.calibrated_runs:
            plot_controllers(folder / f"figure8_calibrated_step_{d:g}.png", cfg.plant.Ts, r.calibrated_runs, d,
                             f"step to {d:g} mm on the calibrated plant ({name}; Figure 8)")
    (folder / "report.md").write_text(report_md(r))
    cal = r.calibration
    if cal is not None:
        head = (f"# Calibrated plant: {cfg.source} with fixed perturbations fitted by `ngmpc reproduce-paper` so that\n"
                f"# simulated CMPC matches the paper's CMPC rise and settling times; worst relative error "
                f"{100 * cal.error:.1f} % (target 10 %).\n\n")
        cal_cfg = parse_config(calibrated_config(cfg, cal.values), cfg.source)
        (folder / "paper_calibrated.toml").write_text(config_like_source(cal_cfg, head))


def summary_line(r: Reproduction, out_dir: str) -> str:
    held = sum(c["holds"] for c in r.found)
    cfg = r.cfg
    if r.physics:
        return (f"Table 2 on {cfg.source}: {len(r.rows)} rows on the physics plant beside the paper's measurements; "
                f"{held} of {len(r.found)} claims hold at every distance. Wrote {out_dir}/")
    return (f"Table 2 on {cfg.source}: {len(r.rows)} rows (identified model and calibrated plant) beside the paper's "
            f"measurements; {held} of {len(r.found)} claims hold at every distance on the identified model, "
            f"{sum(c['holds'] for c in r.calibrated_found)} on the calibrated plant, whose CMPC matches the paper's t_r "
            f"and t_s to {100 * r.calibration.error:.0f} % (target 10 %; report.md says what limits it). Wrote {out_dir}/")


def report_md(r: Reproduction) -> str:
    """``report.md``: Table 2 beside the paper, each claim judged, and the calibration."""
    cfg, rows, found, cal, cal_found, tuned = r.cfg, r.rows, r.found, r.calibration, r.calibrated_found, r.tuned
    f = lambda v, s=".3f": "" if v is None else format(v, s)  # noqa: E731
    L = [f"# The paper's comparison in simulation: {cfg.source}", "",
         ("Plant: `nominal`, the identified linear model of eq. (1) (no perturbations). " if cal is not None else "")
         + "CMPC and NG-CMPC use the "
         "config's Table 1 parameters and give exactly what `ngmpc simulate` gives. The paper gives no parameters for "
         + ("PI or PFC-O, so both were tuned here with the same scenario batch, objective and optimiser as NG-CMPC "
            f"(`ngmpc tune --controller pi|pfc-o`): PI kp {cfg.pi.kp:.4g}, ki {cfg.pi.ki:.4g} ({cfg.pi.anti_windup}; "
            f"objective {tuned['pi'].loss_start:.4g} -> {tuned['pi'].loss_tuned:.4g}), PFC-O CLRT {cfg.pfc_o.clrt_s:.4g} s "
            f"(coincidence {list(cfg.pfc_o.coincidence)}; objective {tuned['pfc-o'].loss_start:.4g} -> "
            f"{tuned['pfc-o'].loss_tuned:.4g}). " if tuned else
            f"PI or PFC-O: they use the config's `[pi]` (kp {cfg.pi.kp:g}, ki {cfg.pi.ki:g}) and `[pfc_o]` (CLRT "
            f"{cfg.pfc_o.clrt_s:g} s) as given (`--no-tune-baselines`). ") +
         ("Rows with `plant = calibrated` use the identified model with fixed perturbations fitted so that CMPC matches "
          "the paper's CMPC column (below; written as `paper_calibrated.toml`)." if cal is not None else
          "Plant: `physics`, the physics model of `[physics_plant]` (docs/physics-plant.md), which the controllers do "
          "not know: they are designed on the identified `[plant]`."), "",
         "| plant | distance [mm] | controller | t_r [s] | paper | t_s [s] | paper | OS [%] | paper | e_ss [mm] | paper |",
         "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        L.append(f"| {r['plant']} | {r['distance_mm']:g} | {r['controller']} | {f(r['t_r_s'])} | {f(r['paper_t_r_s'])} | "
                 f"{f(r['t_s_s'])} | {f(r['paper_t_s_s'])} | {f(r['overshoot_pct'])} | {f(r['paper_overshoot_pct'])} | "
                 f"{f(r['e_ss_mm'], '.2e')} | {f(r['paper_e_ss_mm'])} |")
    L += ["", f"## The paper's claims on the {'identified model' if cal is not None else 'physics plant'}", "",
          "| claim | holds | numbers (simulated) |", "|---|---|---|"]
    for c in found:
        verdict = "yes" if c["holds"] else f"**no** ({c['holds_at']} of {c['of']} distances)"
        L.append(f"| {c['claim']} | {verdict} | {c['numbers']} |")
    if cal is None:
        L += ["", "On the physics plant the rod can stick near the target: see `peak_to_peak_mm` in `ngmpc simulate` "
              "and the `hunting` failures of `ngmpc montecarlo`.", ""]
        return "\n".join(L)
    L += ["", "## The claims on the calibrated plant", "", "| claim | holds | numbers (simulated) |", "|---|---|---|"]
    for c in cal_found:
        verdict = "yes" if c["holds"] else f"**no** ({c['holds_at']} of {c['of']} distances)"
        L.append(f"| {c['claim']} | {verdict} | {c['numbers']} |")
    L += ["", "## Calibration", "",
          f"{cal.evaluated} plants searched (random, then refined around the best) over "
          + ", ".join(f"{k} = {v:.4g}" for k, v in cal.values.items())
          + f" (the fit). Worst relative error of CMPC's t_r and t_s against the paper: **{100 * cal.error:.1f} %** "
          "(target 10 %).", "", "| distance [mm] | t_r sim | t_r paper | t_s sim | t_s paper |", "|---|---|---|---|---|"]
    for d, a, b, c, e in zip(cal.distances, cal.t_r, cal.paper_t_r, cal.t_s, cal.paper_t_s):
        L.append(f"| {d:g} | {a:.3f} | {b:.3f} | {c:.3f} | {e:.3f} |")
    if cal.error > 0.10:
        pt = paper_table2()
        L += ["", f"What limits it: on the rig t_r grows slowly with the distance ({pt[(50.0, 'CMPC')]['t_r_s']:g} s at "
              f"50 mm, {pt[(150.0, 'CMPC')]['t_r_s']:g} s at 150 mm) while t_s at 50 mm is long "
              f"({pt[(50.0, 'CMPC')]['t_s_s']:g} s). In the linear model with dead-zone, delay, gain and friction, the "
              "rise is at the valve's saturated speed, so t_r grows with the distance; the fit that lengthens the "
              "short move's settling (more dead-zone and stiction) also lengthens the long move's rise. The families "
              "available here cannot give both; a pressure-dependent model (the physics plant of issue 9) may."]
    L += ["", "A claim that does not hold here may still hold on the rig: the identified model is linear and has none "
          "of the dead-zone, friction and delay that, on the rig, slow CMPC and give PFC-O its steady-state error "
          "(see `ngmpc montecarlo --controller pfc-o`).", ""]
    return "\n".join(L)


