"""The ``ngmpc`` command line: every command, flag and bound (argparse); no work here."""

from __future__ import annotations

import argparse

from ngmpc_jax import controllers

from . import multihost

EXIT_USAGE = 2
TUNED_CONTROLLERS = ["ng-cmpc", "cmpc", "pi", "pfc-o"]   # the controllers `ngmpc tune` tunes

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
                   help="override a config value (VALUE in TOML syntax; section.table.key for a sub-table "
                        "such as tuning.weights); repeatable")


def _build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="ngmpc", description="Tune, simulate and export NG-CMPC for pneumatic positioning.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("design", help="print the DMPC / observer design and its stability")
    _add_common(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")

    p = sub.add_parser("simulate", help="run the step experiments of the config")
    _add_common(p)
    p.add_argument("--controller", default="ng-cmpc", choices=controllers.names(),
                   help="a controller of the registry: mpc is the unconstrained Laguerre MPC, pi and pfc-o the "
                        f"paper's baselines ([pi], [pfc_o]); --engine realtime runs {', '.join(controllers.names(realtime=True))}")
    p.add_argument("--engine", default="jax", choices=["jax", "realtime"],
                   help="jax: batched JAX rollout; realtime: the NumPy + piqp controller in a plain loop")
    p.add_argument("--distance", dest="distances", action="append", type=float, metavar="MM",
                   help="step distance in mm: the move from experiment.start_mm, negative to retract (repeatable; "
                        "default: experiment.distances_mm)")
    p.add_argument("--gains", metavar="FILE",
                   help="the controller's parameters from this config (a tuned.toml, say) or gains.json of ngmpc "
                        "export (checked as ngmpc verify does); recorded in metrics.json and the plot's title")
    p.add_argument("--json", action="store_true", help="print the results as one JSON object")
    p.add_argument("--trajectory", action="store_true", help="include y_mm and u_pwm arrays in the JSON")
    _add_out(p, "write trajectories.csv, metrics.json and step_responses.png", required=False)
    p = sub.add_parser("montecarlo", help="robustness Monte Carlo over perturbed plants")
    _add_common(p)
    p.add_argument("--gains", metavar="FILE",
                   help="take k, e_max, R, alpha and the observer poles (or the baseline's parameters) from this "
                        "config (a tuned.toml, say) or from a gains.json of ngmpc export (checked as ngmpc verify "
                        "does; FILE ending in .json)")
    p.add_argument("--controller", default="ng-cmpc", choices=[n for n in controllers.names() if n != "mpc"],
                   help="a controller of the registry (its parameters from the config, or from --gains)")
    p.add_argument("--n", "--scenarios", dest="n", type=int, default=1000, metavar="N",
                   help=f"number of perturbed scenarios, in [1, {MAX_SCENARIOS:,}] (default 1000)")
    p.add_argument("--seed", type=int, default=0, help="seed of the perturbation draws, in [0, 2^32)")
    _add_out(p, "write summary.json, scenarios.csv, histograms.png, envelope.png and failures.png")
    multihost.add_flags(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar or stage lines on stderr")

    p = sub.add_parser("tune", help="gradient-tune k, e_max, R, alpha and the observer poles ([tuning])")
    _add_common(p)
    p.add_argument("--controller", default="ng-cmpc", choices=TUNED_CONTROLLERS,
                   help="cmpc (NG-CMPC with k = 0: R, alpha and the observer poles), pi (kp, ki) and pfc-o (clrt_s) "
                        "are tuned with the same batch, objective and optimiser")
    _add_out(p, "write tuned.toml, history.csv, loss.png, step_responses.png and report.md")
    p.add_argument("--no-progress", action="store_true", help="no progress bar or stage lines on stderr")

    p = sub.add_parser("grid", help="grid or random search of the tuned parameters ([tuning.grid]), Pareto front")
    _add_common(p)
    _add_out(p, "write grid.csv, pareto.csv and pareto.png")
    multihost.add_flags(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar or stage lines on stderr")

    p = sub.add_parser("export", help="write the certified gain file, generated C and MATLAB for the rig")
    _add_common(p)
    _add_out(p, "write gains.json, the C controller (ngmpc_controller.h/.c, ngmpc_gains.h/.inc, ngmpc_valves.h/.c), its "
             "test harness (main.c, Makefile, ngmpc_test_vectors.h) and the MATLAB/Octave controller (ngmpc_gains.m, "
             "ngmpc_init.m, ngmpc_step.m, ngmpc_applied.m, ngmpc_check.m)")
    p.add_argument("--force", action="store_true", help="export an uncertified controller, marked certified: false "
                   "(to replace an output folder, see --overwrite)")
    p.add_argument("--montecarlo", type=int, default=0, metavar="N",
                   help=f"run N perturbed scenarios first (N <= {MAX_SCENARIOS:,}) and record the failure rate "
                        "(default: none)")
    p.add_argument("--seed", type=int, default=0, help="Monte Carlo seed (with --montecarlo), in [0, 2^32)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar for --montecarlo on stderr")
    p.add_argument("--sign", metavar="KEY", help="sign gains.json with HMAC-SHA256 under the key in this file "
                   "(at least 32 bytes; ngmpc verify --key KEY then requires it)")

    p = sub.add_parser("reproduce-paper", help="the paper's Table 2 and Figures 6 and 8 in simulation, claims checked")
    _add_common(p)
    _add_out(p, "write table2.csv, figure6_knl.png, figure8_step_<mm>.png, figure8_calibrated_step_<mm>.png, report.md, "
             "paper_calibrated.toml")
    p.add_argument("--no-tune-baselines", action="store_true",
                   help="run PI and PFC-O with the config's [pi] and [pfc_o] instead of tuning them first")
    p.add_argument("--no-progress", action="store_true", help="no progress bars or stage lines on stderr")

    p = sub.add_parser("calibrate", help="fit the physics plant's parameters ([physics_plant]) to measured step "
                                         "responses (a table in the format of the paper's Table 2, or a step log), or "
                                         "the [perturbations] ranges of the linear plant to a step log")
    _add_common(p)
    p.add_argument("--measured", metavar="FILE.csv", help="the measured responses: a table with columns distance_mm, "
                   "controller (CMPC, NG-CMPC, PFC-O, PI), t_r_s, t_s_s, overshoot_pct, e_ss_mm (default: the "
                   "paper's Table 2), or a step log with columns experiment,time_s,r_mm,y_mm,u_pwm (what ngmpc "
                   "run-loop writes): its trajectories are fitted, the physics plant's parameters (plant.kind = "
                   "'physics') or the linear plant's perturbation ranges (plant.kind = 'arx')")
    p.add_argument("--controller", choices=[n for n in controllers.names() if n != "mpc"],
                   help="with a step log: the controller that ran on the rig (default ng-cmpc)")
    p.add_argument("--gains", metavar="FILE", help="with a step log: the controller's parameters from this tuned "
                   "config or gains.json (default: the config's)")
    _add_out(p, "write calibrated.toml and calibration.md (and calibration.json, calibration_<experiment>.png for a "
             "step log)")
    p.add_argument("--n", type=int, default=256, help="random candidates before the refinement, in [1, 100000] "
                   "(default 256; for a step log on the linear model, shared by the 11 delays, at least 8 each)")
    p.add_argument("--rounds", type=int, default=8, help="refinement rounds, in [0, 1000] (default 8), of 64 "
                   "candidates (32 for a step log, per delay on the linear model)")
    p.add_argument("--seed", type=int, default=0, help="seed of the search, in [0, 2^32)")
    p.add_argument("--no-progress", action="store_true", help="no stage lines on stderr")

    p = sub.add_parser("identify", help="identify ARX(3) from a measured log (--data), or on the physics plant as the "
                                        "paper did (section 3)")
    _add_common(p)
    _add_out(p, "writes identified.toml, identification.json, identification.csv, identification.png")
    p.add_argument("--samples", type=int, default=2000,
                   help=f"excitation samples, in [100, {MAX_IDENTIFY_SAMPLES:,}] (default 2000, as the paper)")
    p.add_argument("--seed", type=int, default=0, help="seed of the step sequence, in [0, 2^32)")
    p.add_argument("--nb", type=int, default=1, help="numerator terms (default 1: the form of eq. 1)")
    p.add_argument("--nk", type=int, default=3, help="input delay in samples (default 3: the form of eq. 1)")
    p.add_argument("--data", metavar="LOG.csv", help="identify from this open-loop log measured on the rig (a CSV with "
                   "time, input and output columns) instead of exciting the physics plant")
    p.add_argument("--columns", default="time_s,u_pwm,y_mm", metavar="TIME,INPUT,OUTPUT",
                   help="the log's column names (default time_s,u_pwm,y_mm)")
    p.add_argument("--train", type=float, default=0.7,
                   help="share of the log fitted; the rest validates (default 0.7, in [0.3, 0.9])")

    p = sub.add_parser("compare", help="measured closed-loop step responses (a step log) against the simulation of "
                                       "the same steps with the same controller")
    _add_common(p)
    p.add_argument("--measured", required=True, metavar="STEPS.csv",
                   help="the step log: columns experiment,time_s,r_mm,y_mm,u_pwm (what ngmpc run-loop writes)")
    p.add_argument("--gains", metavar="FILE", help="the controller's parameters from this tuned config or gains.json "
                   "(default: the config's)")
    p.add_argument("--controller", default="ng-cmpc", choices=[n for n in controllers.names() if n != "mpc"],
                   help="the controller that ran on the rig (default ng-cmpc)")
    _add_out(p, "write compare.csv, compare.json and compare_<experiment>.png")

    p = sub.add_parser("verify", help="check a gain file (schema, checksum, shapes, certification) and replay it")
    p.add_argument("file", help="gains.json")
    p.add_argument("--key", metavar="KEY", help="require a valid HMAC-SHA256 signature under the key in this file")

    from .run_loop import add_parser as add_run_loop

    add_run_loop(sub, _add_out)
    return parser
