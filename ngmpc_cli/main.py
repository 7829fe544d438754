"""The ``ngmpc`` command: argparse -> config -> library call -> files. No maths and no report
writing here: every number and every file comes from the library (:mod:`ngmpc_jax`) or the
tuning package (:mod:`tuning`), and this module only parses, checks, calls and prints.

Every error a user can cause (a bad config field, a missing file, a bad flag, an unusable
``--out``) is printed as one line on stderr and exits with code 2, with nothing half-written:
flags, the config and ``--out`` are all checked before the work starts. SIGINT and SIGTERM
print one line and exit with 130 and 143 (:mod:`ngmpc_cli.signals`).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading

from ngmpc_jax import controllers

from . import multihost

__all__ = ["main"]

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
                   help="override a config value (VALUE in TOML syntax); repeatable")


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
                   help="step distance in mm (repeatable; default: experiment.distances_mm)")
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
             "ngmpc_init.m, ngmpc_step.m, ngmpc_check.m)")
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



def _cmd_design(args, cfg) -> None:
    from ngmpc_jax.experiment import design_summary, design_text

    s = design_summary(cfg)
    print(json.dumps(s) if args.json else design_text(cfg, s))


def _cmd_simulate(args, cfg) -> None:
    from ngmpc_jax.experiment import simulate, simulate_text, write_simulate_outputs
    from ngmpc_jax.io import atomic_dir

    out = simulate(cfg, controller=args.controller, distances_mm=args.distances,
                   trajectories=args.trajectory or args.out is not None, engine=args.engine)
    if args.out:
        with atomic_dir(args.out) as tmp:
            write_simulate_outputs(tmp, out, cfg)
    if args.json:
        if not args.trajectory:
            for r in out["results"]:
                r.pop("y_mm", None)
                r.pop("u_pwm", None)
        print(json.dumps(out, allow_nan=False))
        return
    print(simulate_text(out, cfg))
    if args.out:
        print(f"wrote {args.out}/trajectories.csv, metrics.json, step_responses.png")


def _main_process(args) -> bool:
    """Whether this process writes and prints (always, unless one of several with --distributed)."""
    run = getattr(args, "run", None)
    return run is None or run.is_main


def _say(args, line: str) -> None:
    """Print the summary line: process 0 only (with its standard output back)."""
    run = getattr(args, "run", None)
    if run is not None:
        run.speak()
    if _main_process(args):
        print(line)


def _cmd_montecarlo(args, cfg) -> None:
    from ngmpc_jax import __version__
    from ngmpc_jax.experiment import controller_params
    from ngmpc_jax.io import atomic_dir
    from tuning.montecarlo import run_montecarlo, summarise, summary_line, write_outputs

    main = _main_process(args)
    params = controller_params(cfg, args.controller, args.gains)
    res = run_montecarlo(cfg, params, args.n, args.seed, progress=main and not args.no_progress,
                         controller=args.controller)
    if not main:
        return
    summary = summarise(res, controller=args.controller, config=cfg.source, package_version=__version__)
    with atomic_dir(args.out, command=args.command, overwrite=args.overwrite) as tmp:
        write_outputs(tmp, res, summary, cfg)
    _say(args, summary_line(res, summary, args.out))


def _cmd_tune(args, cfg) -> None:
    from ngmpc_jax import __version__
    from ngmpc_jax.io import atomic_dir

    if args.controller in ("pi", "pfc-o"):
        from tuning import baseline_tune

        o = baseline_tune.tune_baseline(cfg, args.controller, progress=not args.no_progress)
        with atomic_dir(args.out) as tmp:
            baseline_tune.write_outputs(tmp, o, cfg, __version__)
        print(baseline_tune.summary_line(o, args.out))
        return
    from tuning.report import summary_line, write_tune_outputs
    from tuning.tune import cmpc_config, tune

    if args.controller == "cmpc":
        cfg = cmpc_config(cfg)
    out = tune(cfg, progress=not args.no_progress, log=lambda msg: print(msg, file=sys.stderr, flush=True))
    with atomic_dir(args.out) as tmp:
        write_tune_outputs(tmp, out, cfg, __version__)
    print(summary_line(out, args.out) + (" (CMPC: nonlinear_gain.k = 0 in tuned.toml, k and e_max not tuned)"
                                         if args.controller == "cmpc" else ""))


def _cmd_grid(args, cfg) -> None:
    from ngmpc_jax.io import atomic_dir
    from tuning.grid import grid_search, summary_line, write_outputs

    main = _main_process(args)
    res = grid_search(cfg, progress=main and not args.no_progress)
    if not main:
        return
    with atomic_dir(args.out, command=args.command, overwrite=args.overwrite) as tmp:
        write_outputs(tmp, res, cfg)
    _say(args, summary_line(res, args.out))


def _cmd_export(args, cfg) -> None:
    from ngmpc_jax import __version__
    from ngmpc_jax.design import params_from_config
    from ngmpc_jax.export import gain_document, summary_line, write_bundle
    from ngmpc_jax.gainfile import check_document, dumps, loads, read_key, sign
    from ngmpc_jax.io import atomic_dir

    key = read_key(args.sign) if args.sign else None
    params = params_from_config(cfg)
    mc = None
    if args.montecarlo:
        from tuning.montecarlo import run_montecarlo, summarise

        from ngmpc_jax.config import replace

        # the failure rate only: no envelope trajectories (export writes no plot)
        res = run_montecarlo(replace(cfg, {"montecarlo.envelope_scenarios": 0}), params, args.montecarlo, args.seed,
                             progress=not args.no_progress)
        mc = summarise(res, controller="ng-cmpc", config=cfg.source, package_version=__version__)
    doc = gain_document(cfg, params, force=args.force, montecarlo=mc, version=__version__)
    if key is not None:
        doc = sign(doc, key)
    text = dumps(doc)
    doc = loads(text)
    if doc["certification"]["certified"]:
        check_document(doc, text, key=key)  # what verify will check, before anything is written
    with atomic_dir(args.out) as tmp:
        write_bundle(tmp, doc, text)
    print(summary_line(doc, args.out, signed=key is not None))


def _cmd_reproduce(args, cfg) -> None:
    from ngmpc_jax.io import atomic_dir
    from tuning.reproduce import reproduce_paper, summary_line, write_outputs

    say = (lambda msg: None) if args.no_progress else (lambda msg: print(f"reproduce-paper: {msg}", file=sys.stderr,
                                                                          flush=True))
    r = reproduce_paper(cfg, tune_baselines=not args.no_tune_baselines, log=say, progress=not args.no_progress)
    with atomic_dir(args.out) as tmp:
        write_outputs(tmp, r)
    print(summary_line(r, args.out))


def _cmd_identify(args, cfg) -> None:
    import dataclasses

    if args.data is not None:
        return _cmd_identify_log(args, cfg)

    from ngmpc_jax.identification import Excitation, identified_config, identify, summary_line, write_outputs
    from ngmpc_jax.io import atomic_dir
    from ngmpc_jax.scenarios import simulated_plant

    if cfg.plant.kind != "physics":
        print(f"note: {cfg.source} has plant.kind = 'arx'; identifying the physics plant of its [physics_plant] section")
    physics = dataclasses.replace(cfg, plant=dataclasses.replace(cfg.plant, kind="physics"))
    idf = identify(simulated_plant(physics), Excitation(samples=args.samples, seed=args.seed), args.nb, args.nk)
    identified_config(cfg, idf)  # the identified model must make a valid design: ConfigError before writing
    with atomic_dir(args.out) as tmp:
        write_outputs(tmp, cfg, idf, seed=args.seed, samples=args.samples)
    print(summary_line(idf, args.out, nb=args.nb, nk=args.nk, samples=args.samples))


def _cmd_identify_log(args, cfg) -> None:
    from ngmpc_jax import rig_log
    from ngmpc_jax.io import atomic_dir

    t, u, y = rig_log.read_log(args.data, tuple(c.strip() for c in args.columns.split(",")))
    idf = rig_log.identify_log(t, u, y, nb=args.nb, nk=args.nk, train=args.train, stroke_mm=cfg.plant.stroke_mm)
    rig_log.identified_config(cfg, idf)  # a valid design, or ConfigError before writing
    for w in idf.warnings:
        print(f"ngmpc identify: warning: {w}", file=sys.stderr)
    with atomic_dir(args.out) as tmp:
        rig_log.write_outputs(tmp, cfg, idf, args.data)
    print(rig_log.summary_line(idf, args.out))


def _cmd_compare(args, cfg) -> None:
    from ngmpc_jax.compare import compare, summary_line, write_outputs
    from ngmpc_jax.experiment import controller_params
    from ngmpc_jax.io import atomic_dir
    from ngmpc_jax.logs import read_steps_csv

    params = controller_params(cfg, args.controller, args.gains)
    res = compare(cfg, read_steps_csv(args.measured), controller=args.controller, params=params,
                  source=args.measured)
    with atomic_dir(args.out) as tmp:
        write_outputs(tmp, res, cfg, args.measured)
    print(summary_line(res, args.out))


_COMMANDS = {"compare": _cmd_compare, "identify": _cmd_identify, "design": _cmd_design, "simulate": _cmd_simulate, "montecarlo": _cmd_montecarlo,
             "tune": _cmd_tune, "grid": _cmd_grid, "export": _cmd_export, "reproduce-paper": _cmd_reproduce}


def _verify(path: str, key_path: str | None = None) -> int:
    import time

    from ngmpc_jax.gainfile import GainFileError, load, read_key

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


def _check_flags(args):
    """The flags, before the config is read and before any work: ConfigError (SettingError) naming the flag
    (or the variable). Returns the distributed settings, or None without ``--distributed``."""
    from ngmpc_jax.config import ConfigError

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
    from ngmpc_jax.config import DISTANCES_MAX  # --distance, like experiment.distances_mm

    if args.command == "simulate" and args.distances and len(args.distances) > DISTANCES_MAX:
        raise ConfigError(f"--distance may be given at most {DISTANCES_MAX} times, got {len(args.distances)}")
    return multihost.check_flags(args) if args.command in multihost.DISTRIBUTED_COMMANDS else None


def _check_with_config(args, cfg) -> None:
    """What the flags and the config allow together (memory bounds), before any work."""
    from ngmpc_jax.config import ConfigError

    n_dist = len(cfg.experiment.distances_mm)
    if args.command == "simulate" and (args.out is not None or args.trajectory):
        n = len(args.distances or cfg.experiment.distances_mm) * cfg.steps
        if n > MAX_TRAJECTORY_SAMPLES:
            raise ConfigError(f"experiment.duration_s: {cfg.steps} samples x {n // cfg.steps} distances = {n} samples "
                              f"of trajectory, more than simulate keeps ({MAX_TRAJECTORY_SAMPLES:,}); shorten the "
                              "experiment or give fewer distances")
    n_mc = {"montecarlo": getattr(args, "n", 0), "export": getattr(args, "montecarlo", 0),
            "tune": cfg.tuning.holdout_n if getattr(args, "controller", None) in ("ng-cmpc", "cmpc") else 0}.get(args.command, 0)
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
    if args.command == "run-loop":  # a gain file, not a config
        from .run_loop import run

        return run(args)
    from ngmpc_jax.hostdevices import use_host_devices

    use_host_devices()
    from ngmpc_jax.config import ConfigError, load_config, plant_warnings
    from ngmpc_jax.distributed import SettingError
    from ngmpc_jax.io import OutputError, reserve

    out = run = None
    rc, line = 0, ""
    try:
        settings = _check_flags(args)
        cfg = load_config(args.config, args.overrides)
        _check_with_config(args, cfg)
        if settings is not None:  # several processes: connected before anything touches a device
            run = args.run = multihost.Run(settings, f"ngmpc {args.command}")
        start_error = None
        if getattr(args, "out", None) is not None and _main_process(args):  # checked, and its temporary
            try:                                                             # folder made, before the work
                out = reserve(args.out, command=args.command, overwrite=args.overwrite)
                if run is not None:  # made again to write: a process 0 killed while computing leaves nothing
                    out.discard()
                    out = None
            except OutputError as exc:
                if run is None:
                    raise
                start_error = _one_line(exc)
        if run is not None:
            run.agree(start_error)
        _COMMANDS[args.command](args, cfg)
    except (ConfigError, OutputError, SettingError) as exc:
        line = _one_line(exc)
        print(f"ngmpc {args.command}: error: {line}", file=sys.stderr)
        rc = EXIT_USAGE
    except KeyboardInterrupt:
        line = "interrupted (SIGINT)"
        print(f"ngmpc {args.command}: {line}", file=sys.stderr)
        rc = 130
    except Exception as exc:
        if run is None:
            raise
        run.fail(exc)  # one line, the others told, exit 1 (never returns)
    finally:
        if out is not None and not out.committed:
            out.discard()
    if run is not None:
        rc = run.end(rc, line)  # a failed run leaves here, a successful one shuts down with the others
    if rc:
        return rc
    if _main_process(args):
        for w in plant_warnings(cfg):  # after the work: a failed command prints its one error line only
            print(f"ngmpc {args.command}: warning: {w}", file=sys.stderr)
    return 0


def _run_verify(path: str, key: str | None = None) -> int:
    import os
    import stat

    from ngmpc_jax.gainfile import MAX_FILE_BYTES  # refuse to read /dev/zero or a stray archive
    from ngmpc_jax.io import show_path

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
    exit with one line and 130 / 143 (:mod:`ngmpc_cli.signals`); called with ``argv`` (the
    tests), it runs in the caller's thread and Ctrl-C gives KeyboardInterrupt's 130."""
    parser = _build_parser()
    args = parser.parse_args(argv)
    if argv is None and threading.current_thread() is threading.main_thread():
        from .signals import run_guarded

        return run_guarded(lambda: _run(args), f"ngmpc {args.command}")
    return _run(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
