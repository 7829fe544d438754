"""``ngmpc run-loop GAINS --plant linear|physics --out DIR``: parsing and the call (no maths here).

The loop, the protocol and the report are :mod:`ngmpc_jax.loop_rig` and
:mod:`ngmpc_jax.loop_controller`; the log's format is :mod:`ngmpc_jax.logs`.
"""

from __future__ import annotations

import sys

__all__ = ["add_parser", "run"]

EXIT_USAGE = 2


def add_parser(sub, add_out) -> None:
    from ngmpc_jax.loop_rig import MAX_DURATION_S, PLANTS

    p = sub.add_parser("run-loop", help="run a verified gain file at its sample rate against a simulated rig in "
                       "another process (UDP on 127.0.0.1), measuring deadline misses and jitter")
    p.add_argument("gains", help="gains.json (the controller process checks it as ngmpc verify does)")
    p.add_argument("--plant", choices=PLANTS, default="linear",
                   help="the rig simulates the gain file's identified model (linear) or the physics model of its "
                        "config's [physics_plant] (physics); default linear")
    p.add_argument("--duration", type=float, default=60.0, metavar="S",
                   help=f"length of the run in s, in (0, {MAX_DURATION_S:g}] (default 60)")
    p.add_argument("--experiment", type=float, metavar="S",
                   help="length of each step experiment in s (default: the config's experiment.duration_s); the "
                        "steps go to each of experiment.distances_mm in turn, from rest")
    p.add_argument("--solver", choices=["piqp", "dual"], default="piqp",
                   help="the controller process's QP: piqp (the independent real-time controller, default) or dual "
                        "(the C's algorithm in NumPy)")
    p.add_argument("--priority", type=int, metavar="N",
                   help="run both processes under SCHED_FIFO at priority N in [1, 99] (Linux; needs root or "
                        "CAP_SYS_NICE; default: normal scheduling)")
    add_out(p, "write steps.csv (experiment, time_s, r_mm, y_mm, u_pwm: the log ngmpc compare reads) and run.json "
               "(deadline misses, period jitter, round trip, controller step time)")
    p.add_argument("--no-progress", action="store_true", help="no progress lines on stderr")


def run(args) -> int:
    from ngmpc_jax.config import ConfigError
    from ngmpc_jax.io import OutputError, atomic_dir, reserve, show_path
    from ngmpc_jax.loop_rig import MAX_DURATION_S, run_loop, summary_line, write_outputs

    out = None
    try:
        if not 0 < args.duration <= MAX_DURATION_S:
            raise ConfigError(f"--duration must be in (0, {MAX_DURATION_S:g}] s, got {args.duration:g}")
        if args.experiment is not None and not 0 < args.experiment <= MAX_DURATION_S:
            raise ConfigError(f"--experiment must be in (0, {MAX_DURATION_S:g}] s, got {args.experiment:g}")
        if args.priority is not None and not 1 <= args.priority <= 99:
            raise ConfigError(f"--priority must be in [1, 99], got {args.priority}")
        import os

        if not os.path.isfile(args.gains):
            raise ConfigError(f"{show_path(args.gains)}: no such gain file")
        out = reserve(args.out, command=args.command, overwrite=args.overwrite)
        log = None if args.no_progress else (lambda m: print(f"ngmpc run-loop: {m}", file=sys.stderr, flush=True))
        res = run_loop(args.gains, plant=args.plant, duration_s=args.duration, experiment_s=args.experiment,
                       solver=args.solver, priority=args.priority, log=log)
        with atomic_dir(args.out) as tmp:
            write_outputs(tmp, res)
    except (ConfigError, OutputError) as exc:
        print(f"ngmpc run-loop: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("ngmpc run-loop: interrupted (SIGINT)", file=sys.stderr)
        return 130
    finally:
        if out is not None and not out.committed:
            out.discard()
    print(summary_line(res, args.out))
    return 0
