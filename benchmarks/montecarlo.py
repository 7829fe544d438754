"""Monte Carlo throughput with the default perturbations of configs/paper.toml.

    python -m benchmarks.montecarlo --n 1000000 --steps 2000 --json

One scenario is one perturbed plant at one distance (100 mm) for ``--steps``
samples of NG-CMPC at ``n_constrained = 1``, streaming metrics, chunked as
``ngmpc montecarlo`` does, with every device (on a CPU, one forced host device
per core unless ``--devices`` says otherwise). Reports wall time (compile
included; the drawing of scenarios and the Jury test too), scenarios/s and
scenario-steps/s.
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
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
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
        **machine(),
    }
    return emit(out, args.json, f"montecarlo: {args.n} scenarios x {args.steps} steps in {wall:.1f} s on {out['devices']} device(s) "
          f"({out['scenarios_per_s']:.3g} scenarios/s, {out['scenario_steps_per_s']:.3g} scenario-steps/s; "
          f"failure rate {100 * s['failure_rate']:.2f} %)")


if __name__ == "__main__":
    sys.exit(main())
