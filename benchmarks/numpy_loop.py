"""The closed loop as a user would write it without this project: Python, NumPy, piqp.

    python -m benchmarks.numpy_loop --steps 2000 --json

One scenario, one sample per Python iteration: the plant step, the observer, the
nonlinear gain, and the constrained QP of eq. (26) solved with piqp through qpsolvers at
every sample (``n_constrained`` rows, default 1), then ``du = L(0)' eta``. Prints one JSON
line with ``steps_per_s`` (scenario-steps per second) and the QP's share of the time.
The design comes from this project (a user would build it once, the same way).
"""

from __future__ import annotations

import argparse
import math
import sys
import time

from ._common import emit, machine, paper_design


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.numpy_loop", description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--n-constrained", type=int, default=1)
    ap.add_argument("--distance", type=float, default=150.0)
    ap.add_argument("--config", default="configs/paper.toml")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    import numpy as np
    import qpsolvers

    from ngmpc_jax.realtime import PIQP_SETTINGS

    cfg, plant, params, _, d = paper_design(args.config, [f"mpc.n_constrained={args.n_constrained}"])
    A, B, Ko = np.asarray(d.A), np.asarray(d.B).ravel(), np.asarray(d.K_obs)
    Om, Psi, L0, M = np.asarray(d.Omega), np.asarray(d.Psi), np.asarray(d.L0), np.asarray(d.M)
    Ap, Bp, Cp = np.asarray(plant.Ap), np.asarray(plant.Bp).ravel(), np.asarray(plant.Cp).ravel()
    k, e_max, r = float(params.k), float(params.e_max), args.distance
    G = np.vstack([M, -M])
    xp, xh, u_prev = np.zeros(3), np.zeros(4), 0.0
    t_qp = 0.0
    ys = np.zeros(args.steps)
    t0 = time.perf_counter()
    for t in range(args.steps):
        y = float(Cp @ xp)
        e = xh[-1] - r
        xs = xh.copy()
        xs[-1] = math.cosh(k * min(max(e, -e_max), e_max)) * e
        h = np.concatenate([np.full(len(M), cfg.mpc.u_max - u_prev), np.full(len(M), u_prev - cfg.mpc.u_min)])
        tq = time.perf_counter()
        eta = qpsolvers.solve_qp(Om, Psi @ xs, G, h, solver="piqp", **PIQP_SETTINGS)
        t_qp += time.perf_counter() - tq
        du = float(L0 @ eta)
        u = u_prev + du
        xh = A @ xh + B * du + Ko * (y - xh[-1])
        xp = Ap @ xp + Bp * u
        u_prev = u
        ys[t] = y
    wall = time.perf_counter() - t0
    out = {"benchmark": "numpy_loop", "steps_per_s": args.steps / wall, "steps": args.steps,
           "n_constrained": args.n_constrained, "wall_s": wall, "qp_fraction": t_qp / wall,
           "final_y_mm": float(ys[-1]), **machine()}
    return emit(out, args.json, f"NumPy + piqp loop: {out['steps_per_s']:.0f} scenario-steps/s "
                f"({args.steps} steps, QP {100 * out['qp_fraction']:.0f} % of the time)")


if __name__ == "__main__":
    sys.exit(main())
