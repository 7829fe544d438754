"""The settling time no controller can beat on a config's Monte Carlo rigs: the full-command arrival.

    python scripts/settling_bound.py configs/physics.toml --n 2000 --seed 99 --target 1.5 \\
        --set 'physics_plant.friction="exact"' --out runs/settling_bound

Each rig of ``ngmpc montecarlo CONFIG --n N --seed SEED`` (the same draws) runs from rest under the
full command (u_max extending, u_min retracting) through the closed loop's plant path; the first
sample at which the rod reaches the settling band's near edge bounds every controller's settling
time from below (ngmpc_jax.bounds, docs/physics-plant.md). Prints the percentiles per distance and
pooled as the Monte Carlo pools settling times, and the share of (rig, distance) pairs slower than
``--target``: if the pooled p95 is above ``--target``, no controller within the limits gets a
settling p95 of ``--target`` or less, counting a move that never settles as over it (the Monte
Carlo leaves those out of its percentiles and fails them as ``not_settled``). Writes
``OUT/bound.json`` and ``OUT/arrival.csv`` (one row per rig). A linear model with end stops or
friction is refused (ngmpc_jax.bounds says why).
"""

from __future__ import annotations

import sys


def main(argv=None) -> int:
    from ngmpc_cli.parser import MAX_SCENARIOS, SEED_LIMIT, _Parser   # ngmpc's limits; a usage error is one line, exit 2

    ap = _Parser(prog="settling_bound", description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("--n", type=int, default=1000, help="rigs, in [1, 10,000,000] (default 1000)")
    ap.add_argument("--seed", type=int, default=0, help="the Monte Carlo's seed, in [0, 2^32)")
    ap.add_argument("--target", type=float, default=None, metavar="S", help="a settling target, s")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ap.add_argument("--out", required=True)
    ap.add_argument("--overwrite", action="store_true", help="replace OUT even if it holds other files")
    args = ap.parse_args(argv)
    for name, ok, rule in (("--n", 1 <= args.n <= MAX_SCENARIOS, f"in [1, {MAX_SCENARIOS:,}]"),
                           ("--seed", 0 <= args.seed < SEED_LIMIT, "in [0, 2^32)"),
                           ("--target", args.target is None or 0.0 < args.target < float("inf"), "positive, finite")):
        if not ok:
            print(f"settling_bound: error: {name} must be {rule}", file=sys.stderr)
            return 2
    # SIGINT / SIGTERM: one line, exit 130 / 143, the half-written output folder removed (as ngmpc does)
    from ngmpc_cli.signals import run_guarded

    return run_guarded(lambda: _run(args), "settling_bound")


def _run(args) -> int:
    import numpy as np

    import ngmpc_jax as ng
    from ngmpc_jax.bounds import arrival_summary, full_command_arrival
    from ngmpc_jax.io import OutputError, atomic_dir, atomic_write_text, write_json
    from ngmpc_jax.scenarios import distance_labels

    try:
        cfg = ng.load_config(args.config, args.overrides)
        with atomic_dir(args.out, command="settling_bound", overwrite=args.overwrite) as tmp:
            t = full_command_arrival(cfg, n=args.n, seed=args.seed)
            dist = list(cfg.experiment.distances_mm)
            s = arrival_summary(t, dist, args.target)
            s.update(config=args.config, overrides=list(args.overrides), seed=args.seed,
                     package_version=ng.__version__)
            write_json(tmp / "bound.json", s)
            head = "scenario," + ",".join(f"arrival_s@{d}" for d in distance_labels(dist))
            rows = [f"{i}," + ",".join("inf" if not np.isfinite(x) else f"{x:.4f}" for x in t[i]) for i in range(t.shape[0])]
            atomic_write_text(tmp / "arrival.csv", "\n".join([head, *rows]) + "\n")
    except (ng.ConfigError, OutputError) as exc:
        print(f"settling_bound: error: {exc}", file=sys.stderr)
        return 2
    fmt = lambda v: "never" if v is None else f"{v:.2f}"  # noqa: E731
    over = lambda st: "" if args.target is None else f", over {args.target:g} s: {100 * st['share_over_target']:.1f} %"  # noqa: E731
    for d, st in s["per_distance"].items():
        print(f"{d:>6} mm: full-command arrival p5 {fmt(st['p5'])} p50 {fmt(st['p50'])} p95 {fmt(st['p95'])} s{over(st)}")
    st = s["pooled"]
    print(f"pooled: p95 {fmt(st['p95'])} s{over(st)}; wrote {args.out}/bound.json and arrival.csv")
    if args.target is not None and (st["p95"] is None or st["p95"] > args.target):
        print(f"no controller within [{cfg.mpc.u_min:g}, {cfg.mpc.u_max:g}] counts settles these rigs with a settling "
              f"p95 of {args.target:g} s or less (a move that never settles counted as over it)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
