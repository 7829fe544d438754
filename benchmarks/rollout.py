"""Nominal NG-CMPC rollout throughput with streaming metrics.

    python -m benchmarks.rollout --batch 16384 --steps 2000 --json

prints one JSON line with ``scenario_steps_per_s``, ``batch``, ``steps``,
``devices``, ``dtype`` (and ``n_constrained``, ``smooth``, ``compile_s``, ``median_s``,
``times_s``, machine facts). By default the batch is sharded over every
device; on a CPU that means one forced host device per core.
"""

from __future__ import annotations

import argparse
import sys
import time

from ._common import emit, force_host_devices, machine, median_time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.rollout", description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=16384)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--n-constrained", type=int, default=1)
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--devices", type=int, default=None, help="host devices on CPU (default: one per core)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--config", default="configs/paper.toml")
    ap.add_argument("--smooth", action="store_true",
                    help="also stream the tuner's smooth surrogates (default: the exact metrics only, as Monte Carlo)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    force_host_devices(args.devices)

    import jax
    import jax.numpy as jnp

    import ngmpc_jax as ng

    cfg = ng.load_config(args.config, [f"mpc.n_constrained={args.n_constrained}"])
    params = ng.params_from_config(cfg)
    static = ng.static_from_config(cfg)
    plant = ng.plant_from_config(cfg.plant)
    dist = jnp.linspace(5.0, cfg.plant.stroke_mm, args.batch)

    def run():
        res = ng.rollout(ng.LoopSpec("ng-cmpc", static, args.steps, cfg.plant.Ts, dtype=args.dtype, smooth=args.smooth),
                         params, dist, plant)
        jax.block_until_ready(res.metrics)

    t0 = time.perf_counter()
    run()
    compile_s = time.perf_counter() - t0
    med, times = median_time(run, args.repeats)
    out = {
        "benchmark": "rollout",
        "scenario_steps_per_s": args.batch * args.steps / med,
        "batch": args.batch,
        "steps": args.steps,
        "devices": len(jax.devices()),
        "dtype": args.dtype,
        "n_constrained": args.n_constrained,
        "smooth": args.smooth,
        "compile_s": compile_s,
        "median_s": med,
        "times_s": times,
        **machine(),
    }
    return emit(out, args.json, f"rollout: {out['scenario_steps_per_s']:.3g} scenario-steps/s "
          f"(B={args.batch}, T={args.steps}, {out['devices']} devices, {args.dtype}, "
          f"n_constrained={args.n_constrained}; median of {args.repeats}: {med:.3f} s; first call {compile_s:.2f} s)")


if __name__ == "__main__":
    sys.exit(main())
