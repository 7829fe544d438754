"""Step latency of the real-time controller (NumPy + piqp through qpsolvers).

    python -m benchmarks.realtime --steps 10000 --n-constrained 3 --json

Drives :class:`ngmpc_jax.realtime.RealtimeController` in closed loop with the
nominal plant through a sequence of steps (each 2 s, alternating distances, so
the constraints bind regularly) and times every ``step`` call. Prints p50, p99
and max in microseconds, and the fraction of samples that solved a QP.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from ._common import emit, machine, paper_design


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.realtime", description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10_000)
    ap.add_argument("--n-constrained", type=int, default=3)
    ap.add_argument("--config", default="configs/paper.toml")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    from ngmpc_jax.realtime import RealtimeController

    cfg, plant, params, static, design = paper_design(args.config, [f"mpc.n_constrained={args.n_constrained}"])
    ctl = RealtimeController.from_design(design, params, static)
    Ap, Bp, Cp = (np.asarray(x, dtype=float) for x in plant)
    Bp, Cp = Bp.ravel(), Cp.ravel()
    refs = [40.0, 160.0, 90.0, 20.0, 120.0]
    xp = np.zeros(3)
    lat = np.empty(args.steps)
    for k in range(args.steps):
        r = refs[(k // 200) % len(refs)]
        y = float(Cp @ xp)
        t0 = time.perf_counter()
        u = ctl.step(y, r)
        lat[k] = time.perf_counter() - t0
        xp = Ap @ xp + Bp * u
    us = lat * 1e6
    out = {
        "benchmark": "realtime",
        "steps": args.steps,
        "n_constrained": args.n_constrained,
        "p50_us": float(np.percentile(us, 50)),
        "p99_us": float(np.percentile(us, 99)),
        "max_us": float(us.max()),
        "qp_fraction": ctl.qp_solves / args.steps,
        **machine(),
    }
    return emit(out, args.json, f"realtime step: p50 {out['p50_us']:.1f} us, p99 {out['p99_us']:.1f} us, max {out['max_us']:.0f} us "
          f"over {args.steps} steps (QP solved on {100 * out['qp_fraction']:.1f} % of samples, "
          f"n_constrained={args.n_constrained})")


if __name__ == "__main__":
    sys.exit(main())
