"""The ``ngmpc`` command: argparse -> config -> library call -> files. No maths here.

Every error a user can cause (a bad config field, a missing file, a bad flag, an
unusable ``--out``) is printed as one line on stderr and exits with code 2, with nothing
half-written: flags, the config and ``--out`` are all checked before the work starts.
SIGINT and SIGTERM print one line and exit with 130 and 143 (:mod:`ngmpc_jax.signals`).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys
import threading
from pathlib import Path

__all__ = ["main"]

EXIT_USAGE = 2

# Bounds of the command-line counts; each keeps a run's memory and time bounded.
SEED_LIMIT = 2**32            # seeds are NumPy SeedSequence / JAX PRNG words: [0, 2^32)
MAX_SCENARIOS = 10_000_000    # montecarlo --n, export --montecarlo: every scenario's metrics, perturbation values
#                               and its scenarios.csv row (~0.5 KB) stay in memory until written: 1e7 is ~5 GB
#                               of CSV text, 8 minutes at the 1e6-in-46-s of the benchmark (README)
MAX_IDENTIFY_SAMPLES = 1_000_000  # identify --samples: 500x the paper's 2000; the regressor, the CSV and the
#                                   plot hold every sample
MAX_TRAJECTORY_SAMPLES = 10_000_000  # simulate --out / --trajectory keep y and u of every sample of every
#                                      distance (~60 bytes per sample in trajectories.csv: 0.6 GB)
MAX_ENVELOPE_VALUES = 100_000_000  # the Monte Carlo envelope keeps scenarios x distances x samples of y (float64:
#                                    0.8 GB)
MAX_DISTANCE_FLAGS = 1000     # --distance, like experiment.distances_mm: each distance multiplies every batch


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse's own convention too)
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def _add_out(p: argparse.ArgumentParser, help: str, required: bool = True) -> None:
    p.add_argument("--out", metavar="DIR", required=required, help=help + "; DIR must not exist, be empty or hold an "
                   "earlier output of this command (see --overwrite)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace DIR even if it holds other files (never a regular file or a symbolic link)")


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", help="TOML config file (see configs/paper.toml)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config value (VALUE in TOML syntax); repeatable")


def _build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="ngmpc", description="Tune, simulate and export NG-CMPC for pneumatic positioning.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("design", help="print the DMPC / observer design and its stability")
    _add_common(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")

    p = sub.add_parser("simulate", help="run the step experiments of the config")
    _add_common(p)
    p.add_argument("--controller", default="ng-cmpc", choices=["ng-cmpc", "cmpc", "mpc", "pi", "pfc-o"],
                   help="mpc: unconstrained Laguerre MPC; pi and pfc-o: the paper's baselines ([pi], [pfc_o]); "
                        "these three on the jax engine only")
    p.add_argument("--engine", default="jax", choices=["jax", "realtime"],
                   help="jax: batched JAX rollout; realtime: the NumPy + piqp controller in a plain loop")
    p.add_argument("--distance", dest="distances", action="append", type=float, metavar="MM",
                   help="step distance in mm (repeatable; default: experiment.distances_mm)")
    p.add_argument("--json", action="store_true", help="print the results as one JSON object")
    p.add_argument("--trajectory", action="store_true", help="include y_mm and u_pwm arrays in the JSON")
    _add_out(p, "write trajectories.csv, metrics.json and step_response.png", required=False)
    p = sub.add_parser("montecarlo", help="robustness Monte Carlo over perturbed plants")
    _add_common(p)
    p.add_argument("--gains", metavar="FILE",
                   help="take k, e_max, R, alpha and the observer poles from this config (e.g. a tuned.toml)")
    p.add_argument("--controller", default="ng-cmpc", choices=["ng-cmpc", "cmpc", "pi", "pfc-o"])
    p.add_argument("--n", type=int, default=1000,
                   help=f"number of perturbed scenarios, in [1, {MAX_SCENARIOS:,}] (default 1000)")
    p.add_argument("--seed", type=int, default=0, help="seed of the perturbation draws, in [0, 2^32)")
    _add_out(p, "write summary.json, scenarios.csv, histograms.png, envelope.png and failures.png")
    p.add_argument("--distributed", action="store_true",
                   help="call jax.distributed.initialize() first (multi-host runs; see the README)")
    p.add_argument("--no-progress", action="store_true")

    p = sub.add_parser("tune", help="gradient-tune k, e_max, R, alpha and the observer poles ([tuning])")
    _add_common(p)
    p.add_argument("--controller", default="ng-cmpc", choices=["ng-cmpc", "pi", "pfc-o"],
                   help="pi (kp, ki) and pfc-o (clrt_s) are tuned with the same batch, objective and optimiser")
    _add_out(p, "write tuned.toml, history.csv, loss.png, step_responses.png and report.md")
    p.add_argument("--no-progress", action="store_true")

    p = sub.add_parser("grid", help="grid or random search of the tuned parameters ([tuning.grid]), Pareto front")
    _add_common(p)
    _add_out(p, "write grid.csv, pareto.csv and pareto.png")
    p.add_argument("--no-progress", action="store_true")

    p = sub.add_parser("export", help="write the certified gain file, generated C and MATLAB for the rig")
    _add_common(p)
    _add_out(p, "write gains.json, ngmpc_controller.h/.c, ngmpc_gains.h/.inc and ngmpc_gains.m")
    p.add_argument("--force", action="store_true", help="export an uncertified controller, marked certified: false "
                   "(to replace an output folder, see --overwrite)")
    p.add_argument("--montecarlo", type=int, default=0, metavar="N",
                   help=f"run N perturbed scenarios first (N <= {MAX_SCENARIOS:,}) and record the failure rate "
                        "(default: none)")
    p.add_argument("--seed", type=int, default=0, help="Monte Carlo seed (with --montecarlo), in [0, 2^32)")
    p.add_argument("--sign", metavar="KEY", help="sign gains.json with HMAC-SHA256 under the key in this file "
                   "(at least 32 bytes; ngmpc verify --key KEY then requires it)")

    p = sub.add_parser("reproduce-paper", help="the paper's Table 2 and Figures 6 and 8 in simulation, claims checked")
    _add_common(p)
    _add_out(p, "write table2.csv, figure6_knl.png, figure8_step_<mm>.png, report.md, paper_calibrated.toml")
    p.add_argument("--no-tune-baselines", action="store_true",
                   help="run PI and PFC-O with the config's [pi] and [pfc_o] instead of tuning them first")

    p = sub.add_parser("identify", help="identify ARX(3) on the physics plant as the paper did (section 3)")
    _add_common(p)
    _add_out(p, "writes identified.toml, identification.json, identification.csv, identification.png")
    p.add_argument("--samples", type=int, default=2000,
                   help=f"excitation samples, in [100, {MAX_IDENTIFY_SAMPLES:,}] (default 2000, as the paper)")
    p.add_argument("--seed", type=int, default=0, help="seed of the step sequence, in [0, 2^32)")
    p.add_argument("--nb", type=int, default=1, help="numerator terms (default 1: the form of eq. 1)")
    p.add_argument("--nk", type=int, default=3, help="input delay in samples (default 3: the form of eq. 1)")

    p = sub.add_parser("verify", help="check a gain file (schema, checksum, shapes, certification) and replay it")
    p.add_argument("file", help="gains.json")
    p.add_argument("--key", metavar="KEY", help="require a valid HMAC-SHA256 signature under the key in this file")
    return parser


def _cmd_export(args, cfg) -> None:
    from . import __version__
    from .codegen import c_files, matlab_script
    from .design import params_from_config
    from .export import gain_document
    from .gainfile import check_document, dumps, loads, read_key, sign
    from .io import atomic_dir

    key = read_key(args.sign) if args.sign else None
    params = params_from_config(cfg)
    mc = None
    if args.montecarlo:
        from tuning.montecarlo import run_montecarlo, summarise

        res = run_montecarlo(cfg, params, args.montecarlo, args.seed, progress=False)
        mc = summarise(res, controller="ng-cmpc", config=cfg.source, package_version=__version__)
    doc = gain_document(cfg, params, force=args.force, montecarlo=mc, version=__version__)
    if key is not None:
        doc = sign(doc, key)
    text = dumps(doc)
    doc = loads(text)
    if doc["certification"]["certified"]:
        check_document(doc, text, key=key)  # what verify will check, before anything is written
    with atomic_dir(args.out) as tmp:
        (tmp / "gains.json").write_text(text)
        for name, body in c_files(doc).items():
            (tmp / name).write_text(body)
        (tmp / "ngmpc_gains.m").write_text(matlab_script(doc))
    c, tv = doc["certification"], doc["test_vectors"]
    mc_note = "" if mc is None else (f"; Monte Carlo failure rate {100 * mc['failure_rate']:.2f} % over "
                                     f"{mc['n_scenarios']} scenarios")
    print(f"exported {'certified' if c['certified'] else 'UNCERTIFIED (--force)'} gains (spectral radius "
          f"{c['spectral_radius']:.4f}, k_nl(e_max) {c['k_nl_at_e_max']:.3f} vs bound {c['knl_stability_bound']:.3f}"
          f"{mc_note}; {len(tv['u_pwm'])} test samples: {tv['saturated_samples']} at a limit, "
          f"{tv['constrained_samples']} constrained, {tv['fault_samples']} sensor faults)"
          f"{', signed' if key is not None else ''} to {args.out}/: gains.json (sha256 {doc['sha256'][:12]}...), "
          "ngmpc_controller.h/.c, ngmpc_gains.h/.inc, ngmpc_gains.m")


def _cmd_reproduce(args, cfg) -> None:
    import tomli_w
    from tuning.calibrate import calibrate, perturbation_of

    from .io import atomic_dir
    from .paper import TABLE2_COLUMNS, calibrated_config, claims, perturbed_rows, reproduce
    from .plotting import plot_controllers, plot_knl

    tuned = {}
    if not args.no_tune_baselines:
        # The paper gives no PI or PFC-O parameters: tune them with NG-CMPC's batch, objective and optimiser.
        from tuning.baseline_tune import tune_baseline

        for kind in ("pi", "pfc-o"):
            o = tune_baseline(cfg, kind, progress=False)
            tuned[kind] = o
            cfg = o.tuned_config
    physics = cfg.plant.kind == "physics"
    rows, runs = reproduce(cfg, "physics" if physics else "nominal")
    found = claims(rows)
    cal = cal_found = None
    if not physics:  # the calibrated plant is the linear model with fitted perturbations
        cal = calibrate(cfg)
        pert, ps = perturbation_of(cal.values, 1, cfg.plant.stroke_mm)
        cal_rows = perturbed_rows(cfg, pert, ps, "calibrated")
        cal_found = claims(cal_rows)
        rows = rows + cal_rows
    name = Path(cfg.source).name
    with atomic_dir(args.out) as tmp:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(TABLE2_COLUMNS)
        for r in rows:
            w.writerow(["" if r[c] is None else (repr(r[c]) if isinstance(r[c], float) else r[c]) for c in TABLE2_COLUMNS])
        (tmp / "table2.csv").write_text(buf.getvalue())
        plot_knl(tmp / "figure6_knl.png", cfg.nonlinear_gain.k, cfg.nonlinear_gain.e_max,
                 f"k_nl(e), k = {cfg.nonlinear_gain.k:g}, e_max = {cfg.nonlinear_gain.e_max:g} mm (Figure 6)")
        for d in cfg.experiment.distances_mm:
            plot_controllers(tmp / f"figure8_step_{d:g}.png", cfg.plant.Ts, runs, d,
                             f"step to {d:g} mm on the {'physics plant' if physics else 'identified model'} "
                             f"({name}; Figure 8)")
        (tmp / "report.md").write_text(_reproduce_report(cfg, rows, found, cal, cal_found, tuned))
        if cal is not None:
            head = (f"# Calibrated plant: {cfg.source} with fixed perturbations fitted by `ngmpc reproduce-paper` so that\n"
                    f"# simulated CMPC matches the paper's CMPC rise and settling times; worst relative error "
                    f"{100 * cal.error:.1f} % (target 10 %).\n\n")
            (tmp / "paper_calibrated.toml").write_text(head + tomli_w.dumps(calibrated_config(cfg, cal.values)))
    held = sum(c["holds"] for c in found)
    if physics:
        print(f"Table 2 on {cfg.source}: {len(rows)} rows on the physics plant beside the paper's measurements; {held} of "
              f"{len(found)} claims hold at every distance. Wrote {args.out}/")
        return
    print(f"Table 2 on {cfg.source}: {len(rows)} rows (identified model and calibrated plant) beside the paper's "
          f"measurements; {held} of {len(found)} claims hold at every distance on the identified model, "
          f"{sum(c['holds'] for c in cal_found)} on the calibrated plant, whose CMPC matches the paper's t_r and t_s to "
          f"{100 * cal.error:.0f} % (target 10 %; report.md says what limits it). Wrote {args.out}/")


def _reproduce_report(cfg, rows, found, cal, cal_found, tuned) -> str:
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
         "| distance [mm] | controller | t_r [s] | paper | t_s [s] | paper | OS [%] | paper | e_ss [mm] | paper |",
         "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        L.append(f"| {r['distance_mm']:g} | {r['controller']} | {f(r['t_r_s'])} | {f(r['paper_t_r_s'])} | "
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
        L += ["", "What limits it: on the rig t_r grows slowly with the distance (0.775 s at 50 mm, 1.103 s at 150 mm) "
              "while t_s at 50 mm is long (1.53 s). In the linear model with dead-zone, delay, gain and friction, the "
              "rise is at the valve's saturated speed, so t_r grows with the distance; the fit that lengthens the "
              "short move's settling (more dead-zone and stiction) also lengthens the long move's rise. The families "
              "available here cannot give both; a pressure-dependent model (the physics plant of issue 9) may."]
    L += ["", "A claim that does not hold here may still hold on the rig: the identified model is linear and has none "
          "of the dead-zone, friction and delay that, on the rig, slow CMPC and give PFC-O its steady-state error "
          "(see `ngmpc montecarlo --controller pfc-o`).", ""]
    return "\n".join(L)


def _verify(path: str, key_path: str | None = None) -> int:
    import time

    from .gainfile import GainFileError, load, read_key

    t0 = time.perf_counter()
    try:
        key = read_key(key_path) if key_path else None
        doc = load(path, key=key)
    except GainFileError as exc:
        print(f"ngmpc verify: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    tv = doc["test_vectors"]
    signed = ("signature checked" if key is not None else
              "signed, signature not checked (no --key)" if "signature" in doc else "not signed")
    extra = (f", {tv['constrained_samples']} constrained, {tv['fault_samples']} sensor faults"
             if "fault_samples" in tv else "")
    print(f"{path}: OK ({doc['schema']}, sha256 {doc['sha256'][:12]}..., {signed}; every derived number "
          f"recomputed; certified, spectral radius {doc['certification']['spectral_radius']:.4f}; {len(tv['u_pwm'])} "
          f"test samples{extra} replayed by the C's algorithm and by the piqp controller to 1e-9) in "
          f"{time.perf_counter() - t0:.2f} s")
    return 0


def _cmd_tune(args, cfg) -> None:
    from tuning.report import summary_line, write_tune_outputs
    from tuning.tune import tune

    from . import __version__
    from .io import atomic_dir

    if args.controller != "ng-cmpc":
        return _tune_baseline(args, cfg, __version__)

    out = tune(cfg, progress=not args.no_progress)
    with atomic_dir(args.out) as tmp:
        write_tune_outputs(tmp, out, cfg, __version__)
    print(summary_line(out, args.out))


def _tune_baseline(args, cfg, version) -> None:
    import numpy as np
    import tomli_w
    from tuning.baseline_tune import tune_baseline

    from .config import config_to_dict
    from .io import atomic_dir
    from .plotting import plot_loss

    o = tune_baseline(cfg, args.controller, progress=not args.no_progress)
    with atomic_dir(args.out) as tmp:
        head = (f"# {args.controller.upper()} tuned by ngmpc-jax {version} from {cfg.source}: objective "
                f"{o.loss_start:.6g} -> {o.loss_tuned:.6g} (same batch, objective and optimiser as NG-CMPC).\n\n")
        (tmp / "tuned.toml").write_text(head + tomli_w.dumps(config_to_dict(o.tuned_config)))
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(["step", "loss", *o.names])
        w.writerows([[h[0], *map(repr, h[1:])] for h in o.history])
        (tmp / "history.csv").write_text(buf.getvalue())
        plot_loss(tmp / "loss.png", np.array([[h[1]] for h in o.history]), 0,
                  f"{args.controller.upper()} tuning objective ({Path(cfg.source).name})")
        L = [f"# {args.controller.upper()} tuning: {cfg.source}", "",
             "Same scenario batch, per-scenario loss, aggregation and optimiser as `ngmpc tune` for NG-CMPC; no "
             "linear certification exists for this controller, so there is no stability penalty.", "",
             "| parameter | start | tuned |", "|---|---|---|"]
        L += [f"| {k} | {o.start[k]:.5g} | {o.tuned[k]:.5g} |" for k in o.names]
        L += ["", f"Objective: {o.loss_start:.6g} -> {o.loss_tuned:.6g} in {o.steps_run} steps ({o.wall_s:.1f} s).", ""]
        (tmp / "report.md").write_text("\n".join(L))
    print(f"Tuned {args.controller.upper()} ({', '.join(f'{k} {o.start[k]:.4g} -> {o.tuned[k]:.4g}' for k in o.names)}) "
          f"in {o.steps_run} steps ({o.wall_s:.0f} s): objective {o.loss_start:.4g} -> {o.loss_tuned:.4g}, same batch "
          f"and objective as NG-CMPC. Wrote {args.out}/")


def _cmd_grid(args, cfg) -> None:
    from tuning.grid import grid_csv, grid_search, pareto_csv, summary_line

    from .io import atomic_dir
    from .plotting import plot_pareto

    res = grid_search(cfg, progress=not args.no_progress)
    with atomic_dir(args.out) as tmp:
        (tmp / "grid.csv").write_text(grid_csv(res))
        (tmp / "pareto.csv").write_text(pareto_csv(res))
        plot_pareto(tmp / "pareto.png", res.columns, res.front, res.criteria,
                    f"{res.n_points} points x {res.n_scenarios} scenarios ({Path(cfg.source).name})")
    print(summary_line(res, args.out))


def _cmd_montecarlo(args, cfg) -> None:
    from .config import ConfigError
    from .experiment import montecarlo_params

    if args.distributed:
        import jax

        try:
            jax.distributed.initialize()
        except Exception as exc:  # noqa: BLE001  (any failure here is the user's set-up)
            msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ConfigError(f"--distributed: jax.distributed.initialize() failed: {msg} "
                              "(set the coordinator address, process count and id; see the README)") from None

    params = montecarlo_params(cfg, args.controller, args.gains)
    from tuning.montecarlo import FAILURE_REASONS, run_montecarlo, scenarios_csv, summarise

    from . import __version__
    from .io import atomic_dir, write_json
    from .metrics import METRIC_NAMES
    from .plotting import plot_envelope, plot_failures, plot_histograms

    res = run_montecarlo(cfg, params, args.n, args.seed, progress=not args.no_progress,
                         controller=args.controller if args.controller in ("pi", "pfc-o") else "ng-cmpc")
    summary = summarise(res, controller=args.controller, config=cfg.source, package_version=__version__)
    with atomic_dir(args.out) as tmp:
        write_json(tmp / "summary.json", summary)
        (tmp / "scenarios.csv").write_text(scenarios_csv(res))
        name = Path(cfg.source).name
        plot_histograms(tmp / "histograms.png", res.metrics, METRIC_NAMES, f"{args.controller.upper()}, {args.n} perturbed plants ({name})")
        if res.envelope:
            plot_envelope(tmp / "envelope.png", res.envelope,
                          f"{args.controller.upper()}: median and p5-p95 of {min(args.n, cfg.montecarlo.envelope_scenarios)} perturbed plants")
        plot_failures(tmp / "failures.png", summary["failures"], args.n, f"failures by reason ({args.controller.upper()})")
    m = summary["metrics"]
    counts = ", ".join(f"{k} {summary['failures'][k]}" for k in FAILURE_REASONS)
    fmt = lambda d: "n/a" if d["p50"] is None else f"{d['p50']:.3f} (p95 {d['p95']:.3f})"  # noqa: E731
    print(f"{args.n} scenarios x {len(res.distances_mm)} distances on {summary['devices']} device(s) in "
          f"{res.wall_s:.1f} s: failure rate {100 * summary['failure_rate']:.2f} % "
          f"({counts}); "
          f"settling {fmt(m['settling_time_s'])} s, overshoot {fmt(m['overshoot_pct'])} %. Wrote {args.out}/")


def _cmd_design(args, cfg) -> None:
    from .experiment import design_summary

    s = design_summary(cfg)
    if args.json:
        print(json.dumps(s))
        return
    fmt = lambda v: ", ".join(f"{x:.6g}" for x in v)  # noqa: E731
    print(f"config: {cfg.source}")
    print(f"augmented eigenvalues (eq. 9): {s['eigenvalues']}")
    print(f"L(0) = [{fmt(s['L0'])}]   (alpha = {cfg.mpc.alpha:g}, N = {cfg.mpc.N})")
    print(f"K_mpc = [{fmt(s['K_mpc'])}]   (eq. 24, Np = {cfg.mpc.Np}, R = {cfg.mpc.R:g})")
    print(f"K_obs = [{fmt(s['K_obs'])}]   (poles {list(cfg.observer.poles)})")
    print(f"k_nl(e_max) = {s['k_nl_at_e_max']:.4f}   (k = {cfg.nonlinear_gain.k:g}, e_max = {cfg.nonlinear_gain.e_max:g} mm)")
    print(f"k_nl stability bound = {s['knl_stability_bound']}   (constant k_nl on the error gain; paper: 2.96)")
    print(f"closed-loop spectral radius: {s['closed_loop_spectral_radius']:.6f} at k_nl = 1, "
          f"{s['closed_loop_spectral_radius_at_k_nl_max']:.6f} at k_nl(e_max)")
    j = s["jury_stable"]
    print(f"Jury test of the nominal loop: {'stable' if j['at_k_nl_1'] else 'UNSTABLE'} at k_nl = 1, "
          f"{'stable' if j['at_k_nl_max'] else 'UNSTABLE'} at k_nl(e_max)")
    rs = s["robust_stability"]
    print(f"robust stability over {rs['n_plants']} perturbed linear plants ([perturbations] gain, poles, delay): "
          f"{100 * rs['stable_fraction_at_k_nl_1']:.1f} % stable at k_nl = 1, "
          f"{100 * rs['stable_fraction_at_k_nl_max']:.1f} % at k_nl(e_max); gain margin {rs['gain_margin']}")


def _fmt_metric(v, unit: str) -> str:
    return "never" if v is None else f"{v:.3f} {unit}"


def _trajectories_csv(out: dict, Ts: float) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["distance_mm", "k", "time_s", "r_mm", "y_mm", "u_pwm"])
    for row in out["results"]:
        for k, (y, u) in enumerate(zip(row["y_mm"], row["u_pwm"])):
            w.writerow([f"{row['distance_mm']:g}", k, f"{k * Ts:.6g}", f"{row['distance_mm']:g}", repr(y), repr(u)])
    return buf.getvalue()


def _cmd_simulate(args, cfg) -> None:
    from .experiment import simulate

    want_traj = args.trajectory or args.out is not None
    out = simulate(cfg, controller=args.controller, distances_mm=args.distances, trajectories=want_traj,
                   engine=args.engine)
    if args.out:
        from .io import atomic_dir, write_json
        from .plotting import plot_step_responses

        with atomic_dir(args.out) as tmp:
            (tmp / "trajectories.csv").write_text(_trajectories_csv(out, cfg.plant.Ts))
            metrics = {"controller": out["controller"], "config": cfg.source,
                       "results": [{k: v for k, v in r.items() if k not in ("y_mm", "u_pwm")} for r in out["results"]]}
            write_json(tmp / "metrics.json", metrics)
            plot_step_responses(tmp / "step_response.png", cfg.plant.Ts, out["results"],
                                f"{out['controller'].upper()} step responses ({Path(cfg.source).name})")
    if args.json:
        if not args.trajectory:
            for r in out["results"]:
                r.pop("y_mm", None)
                r.pop("u_pwm", None)
        print(json.dumps(out, allow_nan=False))
        return
    print(f"{out['controller'].upper()} on {cfg.source}:")
    print(f"{'distance':>10} {'rise':>10} {'settling':>10} {'overshoot':>10} {'e_ss':>12} {'max|u|':>8}")
    for r in out["results"]:
        print(f"{r['distance_mm']:>7g} mm {_fmt_metric(r['rise_time_s'], 's'):>10} "
              f"{_fmt_metric(r['settling_time_s'], 's'):>10} {r['overshoot_pct']:>8.3f} % "
              f"{r['steady_state_error_mm']:>9.2e} mm {r['max_abs_u_pwm']:>8.1f}")
    if args.out:
        print(f"wrote {args.out}/trajectories.csv, metrics.json, step_response.png")


def _cmd_identify(args, cfg) -> None:
    import tomli_w

    from .config import ConfigError, config_to_dict, replace
    from .identification import Excitation, identify
    from .io import atomic_dir, write_json
    from .plotting import plot_identification
    from .scenarios import simulated_plant

    if cfg.plant.kind != "physics":
        print(f"note: {cfg.source} has plant.kind = 'arx'; identifying the physics plant of its [physics_plant] section")
    idf = identify(simulated_plant(_physics(cfg)), Excitation(samples=args.samples, seed=args.seed), args.nb, args.nk)
    summary = {**idf.summary(), "config": cfg.source, "seed": args.seed}
    try:  # the identified model must make a valid design
        raw = config_to_dict(replace(cfg, {"plant.Ap": idf.Ap, "plant.Bp": idf.Bp, "plant.Cp": idf.Cp,
                                           "plant.kind": "physics"}))
    except ConfigError as exc:
        raise ConfigError(f"the identified model is not usable: {exc}") from None
    header = (f"# ARX(3) identified by `ngmpc identify {cfg.source}` (seed {args.seed}, {args.samples} samples):\n"
              f"# fit {idf.fit_pct:.2f} % (NRMSE of the simulated model, initial state estimated; from rest "
              f"{idf.fit_pct_zero_ic:.2f} %), dominant pole {summary['dominant_pole']:.5f}.\n"
              "# [plant] is the identified model (the controller's design model); plant.kind = 'physics' simulates\n"
              "# the physics plant of [physics_plant] in closed loop.\n")
    with atomic_dir(args.out) as tmp:
        (tmp / "identified.toml").write_text(header + tomli_w.dumps(raw))
        write_json(tmp / "identification.json", summary)
        rows = ["k,t_s,u_pwm,y_mm,y_sim_mm"] + [f"{k},{k * cfg.plant.Ts:.6g},{u!r},{y!r},{ys!r}" for k, (u, y, ys) in
                                               enumerate(zip(idf.u.tolist(), idf.y.tolist(), idf.y_sim.tolist()))]
        (tmp / "identification.csv").write_text("\n".join(rows) + "\n")
        plot_identification(tmp / "identification.png", cfg.plant.Ts, idf.u, idf.y, idf.y_sim,
                            f"ARX(3) identified on the physics plant: fit {idf.fit_pct:.1f} %")
    poles = ", ".join(f"{p:.4f}" if isinstance(p, float) else f"{p[0]:.4f}{p[1]:+.4f}j" for p in summary["poles"])
    print(f"identified ARX(3) (nb={args.nb}, nk={args.nk}) on {args.samples} samples: fit {idf.fit_pct:.2f} % "
          f"(from rest {idf.fit_pct_zero_ic:.2f} %), "
          f"poles {poles}; wrote {args.out}/identified.toml, identification.json, identification.csv, "
          "identification.png")


def _physics(cfg):
    import dataclasses

    return dataclasses.replace(cfg, plant=dataclasses.replace(cfg.plant, kind="physics"))


_COMMANDS = {"identify": _cmd_identify, "design": _cmd_design, "simulate": _cmd_simulate, "montecarlo": _cmd_montecarlo,
             "tune": _cmd_tune, "grid": _cmd_grid, "export": _cmd_export, "reproduce-paper": _cmd_reproduce}


def _check_flags(args) -> None:
    """The flags, before the config is read and before any work: ConfigError naming the flag."""
    from .config import ConfigError

    seed = getattr(args, "seed", None)
    if seed is not None and not 0 <= seed < SEED_LIMIT:
        raise ConfigError(f"--seed must be in [0, 2^32), got {seed}")
    if args.command == "montecarlo" and not 1 <= args.n <= MAX_SCENARIOS:
        raise ConfigError(f"--n must be in [1, {MAX_SCENARIOS:,}] (every scenario's results are kept in memory), "
                          f"got {args.n}")
    if args.command == "export" and not 0 <= args.montecarlo <= MAX_SCENARIOS:
        raise ConfigError(f"--montecarlo must be in [0, {MAX_SCENARIOS:,}] (0: none), got {args.montecarlo}")
    if args.command == "identify":
        if not 100 <= args.samples <= MAX_IDENTIFY_SAMPLES:
            raise ConfigError(f"--samples must be in [100, {MAX_IDENTIFY_SAMPLES:,}], got {args.samples}")
        if not (1 <= args.nb and 1 <= args.nk and args.nk + args.nb - 1 <= 3):
            raise ConfigError(f"--nb and --nk must satisfy 1 <= nk and nk + nb - 1 <= 3 (ARX(3)), got nb={args.nb}, "
                              f"nk={args.nk}")
    if args.command == "simulate" and args.distances and len(args.distances) > MAX_DISTANCE_FLAGS:
        raise ConfigError(f"--distance may be given at most {MAX_DISTANCE_FLAGS} times, got {len(args.distances)}")


def _check_with_config(args, cfg) -> None:
    """What the flags and the config allow together (memory bounds), before any work."""
    from .config import ConfigError

    n_dist = len(cfg.experiment.distances_mm)
    if args.command == "simulate" and (args.out is not None or args.trajectory):
        n = len(args.distances or cfg.experiment.distances_mm) * cfg.steps
        if n > MAX_TRAJECTORY_SAMPLES:
            raise ConfigError(f"experiment.duration_s: {cfg.steps} samples x {n // cfg.steps} distances = {n} samples "
                              f"of trajectory, more than simulate keeps ({MAX_TRAJECTORY_SAMPLES:,}); shorten the "
                              "experiment or give fewer distances")
    n_mc = {"montecarlo": getattr(args, "n", 0), "export": getattr(args, "montecarlo", 0),
            "tune": cfg.tuning.holdout_n if getattr(args, "controller", None) == "ng-cmpc" else 0}.get(args.command, 0)
    env = min(n_mc, cfg.montecarlo.envelope_scenarios)
    if env and env * n_dist * cfg.steps > MAX_ENVELOPE_VALUES:
        most = max(MAX_ENVELOPE_VALUES // (n_dist * cfg.steps), 0)
        raise ConfigError(f"montecarlo.envelope_scenarios must be <= {most} for {n_dist} distances of {cfg.steps} "
                          f"samples (the envelope keeps scenarios x distances x samples <= {MAX_ENVELOPE_VALUES:,} "
                          f"values), got {cfg.montecarlo.envelope_scenarios}")


def _one_line(exc) -> str:
    msg = str(exc)
    return msg if msg.isprintable() else "".join(c if c.isprintable() else repr(c)[1:-1] for c in msg)


def _run(args) -> int:
    """The command after parsing: checks, then the work; the exit code."""
    if args.command == "verify":  # a gain file, not a config; NumPy and piqp only
        return _run_verify(args.file, args.key)
    from .hostdevices import use_host_devices

    use_host_devices()
    from .config import ConfigError, load_config, plant_warnings
    from .io import OutputError, reserve

    out = None
    try:
        _check_flags(args)
        cfg = load_config(args.config, args.overrides)
        _check_with_config(args, cfg)
        if getattr(args, "out", None) is not None:  # checked and its temporary folder made before the work
            out = reserve(args.out, command=args.command, overwrite=args.overwrite)
        _COMMANDS[args.command](args, cfg)
    except (ConfigError, OutputError) as exc:
        print(f"ngmpc {args.command}: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"ngmpc {args.command}: interrupted (SIGINT)", file=sys.stderr)
        return 130
    finally:
        if out is not None and not out.committed:
            out.discard()
    for w in plant_warnings(cfg):  # after the work: a failed command prints its one error line only
        print(f"ngmpc {args.command}: warning: {w}", file=sys.stderr)
    return 0


def _run_verify(path: str, key: str | None = None) -> int:
    import os
    import stat

    from .gainfile import MAX_FILE_BYTES  # refuse to read /dev/zero or a stray archive
    from .io import show_path

    def fail(why):
        print(f"ngmpc verify: error: {show_path(path) or repr(path)}: {why}", file=sys.stderr)
        return EXIT_USAGE

    if path == "":
        return fail("the file name is empty")
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return fail("no such file")
    except OSError as exc:
        return fail(f"cannot read ({exc.strerror})")
    if not stat.S_ISREG(st.st_mode):
        return fail("not a regular file")
    if st.st_size > MAX_FILE_BYTES:
        return fail(f"too large for a gain file ({st.st_size} bytes; at most {MAX_FILE_BYTES})")
    try:
        return _verify(path, key)
    except RecursionError:
        return fail("nested too deeply to be a gain file")


def main(argv: list[str] | None = None) -> int:
    """The ``ngmpc`` command. Run as a program (``argv`` None, main thread), SIGINT and SIGTERM
    exit with one line and 130 / 143 (:mod:`ngmpc_jax.signals`); called with ``argv`` (the
    tests), it runs in the caller's thread and Ctrl-C gives KeyboardInterrupt's 130."""
    parser = _build_parser()
    args = parser.parse_args(argv)
    if argv is None and threading.current_thread() is threading.main_thread():
        from .signals import run_guarded

        return run_guarded(lambda: _run(args), f"ngmpc {args.command}")
    return _run(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
