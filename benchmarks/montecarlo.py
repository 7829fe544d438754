"""Monte Carlo throughput with the default perturbations of configs/paper.toml.

    python -m benchmarks.montecarlo --n 1000000 --steps 2000 --json

One scenario is one perturbed plant at one distance (100 mm) for ``--steps``
samples of NG-CMPC at ``n_constrained = 1``, streaming metrics, chunked as
``ngmpc montecarlo`` does, with every device (on a CPU, one forced host device
per core unless ``--devices`` says otherwise). Reports wall time (compile
included; the drawing of scenarios and the Jury test too), scenarios/s and
scenario-steps/s, and the same for a second, warm call (``warm_*``: compiled programs
reused; ``--warm 0`` skips it).

``--cores K`` pins the process to its first ``K`` cores before JAX starts (Linux), so that
one device on one core can be set against one device on every core: on a CPU one device
already runs a program's independent kernels on every core's thread (XLA's thunk executor),
so ``devices`` devices can at best run ``devices`` x the one-core rate, and that over the
one-device rate bounds what more devices can gain on this machine.
"""

from __future__ import annotations

import argparse
import sys
import time

from ._common import emit, force_host_devices, machine


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.montecarlo", description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--chunk", type=int, default=16384)
    ap.add_argument("--devices", type=int, default=None)
    ap.add_argument("--config", default="configs/paper.toml")
    ap.add_argument("--cores", type=int, default=None, help="pin the process to its first K cores (Linux)")
    ap.add_argument("--warm", type=int, default=1, choices=[0, 1], help="also time a second, warm call (default 1)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    import os

    if args.cores is not None:
        if not hasattr(os, "sched_setaffinity"):
            ap.error("--cores needs Linux (os.sched_setaffinity)")
        cores = sorted(os.sched_getaffinity(0))
        if not 1 <= args.cores <= len(cores):
            ap.error(f"--cores must be between 1 and the {len(cores)} cores this process may use")
        os.sched_setaffinity(0, cores[:args.cores])
    force_host_devices(args.devices)

    import jax

    import ngmpc_jax as ng
    from tuning.montecarlo import run_montecarlo, summarise

    from ngmpc_jax.config import replace

    # the tuning horizon is irrelevant here, but a rule ties it to the experiment's: cleared
    cfg = replace(ng.load_config(args.config), {"tuning.duration_s": None, "experiment.distances_mm": [100.0],
                                               "experiment.duration_s": args.steps * 0.01,
                                               "montecarlo.chunk_size": args.chunk, "montecarlo.envelope_scenarios": 0})
    params = ng.params_from_config(cfg)
    t0 = time.perf_counter()
    res = run_montecarlo(cfg, params, args.n, 0, progress=False)
    wall = time.perf_counter() - t0
    s = summarise(res, controller="ng-cmpc", config=args.config, package_version=ng.__version__)
    warm = None
    if args.warm:
        t0 = time.perf_counter()
        again = run_montecarlo(cfg, params, args.n, 0, progress=False)
        warm = time.perf_counter() - t0
        if summarise(again, controller="ng-cmpc", config=args.config,
                     package_version=ng.__version__)["failure_rate"] != s["failure_rate"]:
            raise SystemExit("montecarlo benchmark: the warm call gave other numbers than the first")
    out = {
        "benchmark": "montecarlo",
        "n_scenarios": args.n,
        "steps": args.steps,
        "devices": len(jax.devices()),
        "dtype": cfg.montecarlo.dtype,
        "wall_s": wall,
        "scenarios_per_s": args.n / wall,
        "scenario_steps_per_s": args.n * args.steps / wall,
        "failure_rate": s["failure_rate"],
        "cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        **({"warm_s": warm, "warm_scenario_steps_per_s": args.n * args.steps / warm} if warm else {}),
        **machine(),
    }
    return emit(out, args.json, f"montecarlo: {args.n} scenarios x {args.steps} steps in {wall:.1f} s on {out['devices']} device(s) "
          f"({out['scenarios_per_s']:.3g} scenarios/s, {out['scenario_steps_per_s']:.3g} scenario-steps/s; "
          f"failure rate {100 * s['failure_rate']:.2f} %)"
          + (f"; warm call {warm:.1f} s ({out['warm_scenario_steps_per_s']:.3g} scenario-steps/s)" if warm else ""))


if __name__ == "__main__":
    sys.exit(main())
