"""The ``ngmpc`` command: argparse -> config -> library call -> files. No maths and no report
writing here: every number and every file comes from the library (:mod:`ngmpc_jax`) or the
tuning package (:mod:`tuning`), and this module only parses, checks, calls and prints.

Every error a user can cause (a bad config field, a missing file, a bad flag, an unusable
``--out``) is printed as one line on stderr and exits with code 2, with nothing half-written:
flags, the config and ``--out`` are all checked before the work starts. SIGINT and SIGTERM
print one line and exit with 130 and 143 (:mod:`ngmpc_cli.signals`).
"""

from __future__ import annotations

import json
import sys
import threading

from . import multihost
from .parser import (EXIT_USAGE, MAX_ENVELOPE_VALUES, MAX_IDENTIFY_SAMPLES, MAX_SCENARIOS,  # noqa: F401
                     MAX_TRAJECTORY_SAMPLES, SEED_LIMIT, _build_parser)

__all__ = ["main"]

LOW_FIT_PCT = 80.0   # identify warns below this fit (the paper's identification: 85.6 % on the physics plant)


def _cmd_design(args, cfg) -> None:
    from ngmpc_jax.experiment import design_summary, design_text

    s = design_summary(cfg)
    print(json.dumps(s) if args.json else design_text(cfg, s))


def _cmd_simulate(args, cfg) -> None:
    from ngmpc_jax.experiment import controller_params, gains_record, simulate, simulate_text, write_simulate_outputs
    from ngmpc_jax.io import atomic_dir

    params = None if args.gains is None else controller_params(cfg, args.controller, args.gains)
    out = simulate(cfg, controller=args.controller, distances_mm=args.distances,
                   trajectories=args.trajectory or args.out is not None, engine=args.engine, params=params)
    out["gains"] = gains_record(cfg, args.gains)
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
    from ngmpc_jax.experiment import controller_params, gains_record
    from ngmpc_jax.io import atomic_dir
    from tuning.montecarlo import run_montecarlo, summarise, summary_line, write_outputs

    main = _main_process(args)
    params = controller_params(cfg, args.controller, args.gains)
    res = run_montecarlo(cfg, params, args.n, args.seed, progress=main and not args.no_progress,
                         controller=args.controller)
    if not main:
        return
    summary = summarise(res, controller=args.controller, config=cfg.source, package_version=__version__,
                        gains=gains_record(cfg, args.gains))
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


def _cmd_calibrate(args, cfg) -> None:
    from ngmpc_jax.config import ConfigError
    from ngmpc_jax.io import atomic_dir
    from tuning.calibration_io import default_measured, load_measured
    from tuning.trajectory_calibrate import is_step_log

    path = args.measured or default_measured()
    say = (lambda msg: None) if args.no_progress else (lambda msg: print(f"calibrate: {msg}", file=sys.stderr,
                                                                          flush=True))
    if is_step_log(path):   # a rig's closed-loop log: the trajectories themselves are fitted
        from ngmpc_jax.experiment import controller_params
        from ngmpc_jax.logs import read_steps_csv
        from tuning import trajectory_calibrate as tc

        controller = args.controller or "ng-cmpc"
        logged = read_steps_csv(path)   # LogError naming the row or column, before any work
        params = controller_params(cfg, controller, args.gains)
        cal = tc.calibrate_trajectories(cfg, logged, controller=controller, params=params, source=path,
                                        n_random=args.n, rounds=args.rounds, seed=args.seed, log=say)
        with atomic_dir(args.out) as tmp:
            tc.write_outputs(tmp, cal)
        print(tc.summary_line(cal, args.out))
        return
    from tuning import calibration_io as cio
    from tuning.physics_calibrate import calibrate

    measured = load_measured(path)  # ConfigError naming the file and field, before any work
    if args.controller or args.gains:
        raise ConfigError(f"--{'controller' if args.controller else 'gains'}: only for a step log (columns "
                          f"experiment,time_s,r_mm,y_mm,u_pwm); {path} is a table of step metrics, one row per "
                          "controller and distance")
    cal = calibrate(cfg, measured, source=args.measured or "the paper's Table 2", n_random=args.n,
                    rounds=args.rounds, seed=args.seed, log=say)
    with atomic_dir(args.out) as tmp:
        cio.write_outputs(tmp, cal)
    print(cio.summary_line(cal, args.out))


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
    ex = Excitation.for_stroke(cfg.plant.stroke_mm, samples=args.samples, seed=args.seed)
    idf = identify(simulated_plant(physics), ex, args.nb, args.nk)
    if idf.fit_pct < LOW_FIT_PCT:
        print(f"ngmpc identify: warning: the fit is {idf.fit_pct:.1f} %, below {LOW_FIT_PCT:g} %: the ARX(3) model "
              "explains the excitation poorly (check identification.png)", file=sys.stderr)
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
             "tune": _cmd_tune, "grid": _cmd_grid, "export": _cmd_export, "reproduce-paper": _cmd_reproduce,
             "calibrate": _cmd_calibrate}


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
    if args.command == "calibrate" and not (1 <= args.n <= 100_000 and 0 <= args.rounds <= 1000):
        raise ConfigError(f"--n must be in [1, 100000] and --rounds in [0, 1000], got {args.n} and {args.rounds}")
    from ngmpc_jax.config import DISTANCES_MAX  # --distance, like experiment.distances_mm

    if args.command == "simulate" and args.distances and len(args.distances) > DISTANCES_MAX:
        raise ConfigError(f"--distance may be given at most {DISTANCES_MAX} times, got {len(args.distances)}")
    return multihost.check_flags(args) if args.command in multihost.DISTRIBUTED_COMMANDS else None


def _load(args, load_config, ConfigError):
    """The config with the flags that edit it: ``--distance`` replaces ``experiment.distances_mm``
    (so they are validated together with ``experiment.start_mm``, and named as the flag)."""
    dist = getattr(args, "distances", None) if args.command == "simulate" else None
    if not dist:
        return load_config(args.config, args.overrides)
    edit = "experiment.distances_mm=[" + ", ".join(repr(float(d)) for d in dist) + "]"
    try:
        return load_config(args.config, [*(args.overrides or []), edit])
    except ConfigError as e:
        msg = str(e)
        if msg.startswith("experiment.distances_mm["):
            i = int(msg[len("experiment.distances_mm["):].split("]", 1)[0])
            raise ConfigError(f"--distance {dist[i]:g}: " + msg.split(" ", 1)[1]) from None
        raise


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
    from ngmpc_jax.config import ConfigError, load_config, plant_warnings
    from ngmpc_jax.distributed import SettingError
    from ngmpc_jax.io import OutputError, reserve

    out = run = None
    rc, line = 0, ""
    try:
        settings = _check_flags(args)
        cfg = _load(args, load_config, ConfigError)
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
        run.fail(exc)  # one line, the others told, exit 3 or 1 (never returns)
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
