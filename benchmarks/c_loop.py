"""The nominal NG-CMPC loop as a small hand-written C program: the near-hardware yardstick.

    python -m benchmarks.c_loop --batch 16384 --steps 2000 --json

Generates C for the loop of :mod:`ngmpc_jax.controller` with ``n_constrained = 1`` (the
clip), the nominal plant in double (as the JAX rollout simulates it) and the controller in
``--dtype``; streaming exact metrics (10-90 % crossings, last sample outside the band,
maximum, steady-state error, max |u|), as ``rollout(..., smooth=False)`` computes them.
Structure of arrays over blocks of 64 scenarios (``#pragma omp simd`` across a block),
``#pragma omp parallel for`` over blocks, ``gcc -O3 -march=native -fopenmp``. Compiled at run
time; prints one JSON line with ``scenario_steps_per_s``, ``threads``, and the batch means of
overshoot and settling time (which the smoke test checks against the JAX rollout).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from ._common import emit, machine

SOURCE = r"""
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include <omp.h>
typedef @REAL@ real;
#define NB 64
@CONSTS@
int main(int argc, char **argv) {
    int B, T, reps, rep, b0;
    double best = 1e300, sum_os = 0.0, sum_ts = 0.0;
    double *os_out, *ts_out;
    if (argc != 4) return 2;
    B = atoi(argv[1]); T = atoi(argv[2]); reps = atoi(argv[3]);
    os_out = malloc(sizeof(double) * (size_t)B); ts_out = malloc(sizeof(double) * (size_t)B);
    for (rep = 0; rep < reps; ++rep) {
        struct timespec t0, t1;
        double s;
        clock_gettime(CLOCK_MONOTONIC, &t0);
        #pragma omp parallel for schedule(static)
        for (b0 = 0; b0 < B; b0 += NB) {
            double x0[NB], x1[NB], x2[NB];
            real h0[NB], h1[NB], h2[NB], h3[NB], up[NB], r[NB], yprev[NB], ymax[NB], t10[NB], t90[NB], ess[NB], umax[NB];
            int last[NB];
            int j, k, nb = (B - b0) < NB ? (B - b0) : NB;
            for (j = 0; j < NB; ++j) {
                int b = b0 + (j < nb ? j : nb - 1);
                x0[j] = x1[j] = x2[j] = 0.0;
                h0[j] = h1[j] = h2[j] = h3[j] = up[j] = 0;
                r[j] = (real)(5.0 + (STROKE - 5.0) * (B > 1 ? (double)b / (double)(B - 1) : 0.0));
                yprev[j] = 0; ymax[j] = -1e30f; t10[j] = -1; t90[j] = -1; ess[j] = 0; umax[j] = 0; last[j] = -1;
            }
            for (k = 0; k < T; ++k) {
                const real kf = (real)k, ss = (real)(k >= T - SS ? 1 : 0);
                #pragma omp simd
                for (j = 0; j < NB; ++j) {
                    double yd = CP0 * x0[j] + CP1 * x1[j] + CP2 * x2[j];
                    real y = (real)yd, e = h3[j] - r[j];
                    real sat = e < -EMAX ? -EMAX : (e > EMAX ? EMAX : e);
                    real g = (real)cosh((real)KNL * sat);
                    real du = -(KM0 * h0[j] + KM1 * h1[j] + KM2 * h2[j] + KM3 * (g * e));
                    real lo = UMIN - up[j], hi = UMAX - up[j], u, inn, n0, n1, n2, n3, err, lev, dy, fr;
                    double ud, nx0, nx1, nx2;
                    du = du < lo ? lo : (du > hi ? hi : du);
                    u = up[j] + du;
                    inn = y - h3[j];
                    n0 = A00 * h0[j] + A01 * h1[j] + A02 * h2[j] + A03 * h3[j] + B0 * du + KO0 * inn;
                    n1 = A10 * h0[j] + A11 * h1[j] + A12 * h2[j] + A13 * h3[j] + B1 * du + KO1 * inn;
                    n2 = A20 * h0[j] + A21 * h1[j] + A22 * h2[j] + A23 * h3[j] + B2 * du + KO2 * inn;
                    n3 = A30 * h0[j] + A31 * h1[j] + A32 * h2[j] + A33 * h3[j] + B3 * du + KO3 * inn;
                    h0[j] = n0; h1[j] = n1; h2[j] = n2; h3[j] = n3; up[j] = u;
                    ud = (double)u;
                    nx0 = AP00 * x0[j] + AP01 * x1[j] + AP02 * x2[j] + BP0 * ud;
                    nx1 = AP10 * x0[j] + AP11 * x1[j] + AP12 * x2[j] + BP1 * ud;
                    nx2 = AP20 * x0[j] + AP21 * x1[j] + AP22 * x2[j] + BP2 * ud;
                    x0[j] = nx0; x1[j] = nx1; x2[j] = nx2;
                    /* streaming exact metrics */
                    err = y - r[j];
                    dy = y - yprev[j];
                    lev = (real)0.1 * r[j];
                    fr = dy > 0 ? (lev - yprev[j]) / dy : 0;
                    t10[j] = (t10[j] < 0 && y >= lev) ? (k == 0 ? 0 : (kf - 1 + fr) * (real)TS) : t10[j];
                    lev = (real)0.9 * r[j];
                    fr = dy > 0 ? (lev - yprev[j]) / dy : 0;
                    t90[j] = (t90[j] < 0 && y >= lev) ? (k == 0 ? 0 : (kf - 1 + fr) * (real)TS) : t90[j];
                    last[j] = fabs((double)err) > BAND * (double)r[j] ? k : last[j];
                    ymax[j] = y > ymax[j] ? y : ymax[j];
                    ess[j] += ss * (err < 0 ? -err : err);
                    umax[j] = (u < 0 ? -u : u) > umax[j] ? (u < 0 ? -u : u) : umax[j];
                    yprev[j] = y;
                }
            }
            for (j = 0; j < nb; ++j) {
                double osv = (ymax[j] - r[j]) / r[j] * 100.0;
                os_out[b0 + j] = osv > 0 ? osv : 0.0;
                ts_out[b0 + j] = last[j] >= T - 1 ? -1.0 : (last[j] + 1) * TS;
                (void)t10[j]; (void)t90[j]; (void)ess[j]; (void)umax[j];
            }
        }
        clock_gettime(CLOCK_MONOTONIC, &t1);
        s = (double)(t1.tv_sec - t0.tv_sec) + 1e-9 * (double)(t1.tv_nsec - t0.tv_nsec);
        if (s < best) best = s;
        printf("run %.9f\n", s);
    }
    for (b0 = 0; b0 < B; ++b0) { sum_os += os_out[b0]; sum_ts += ts_out[b0]; }
    printf("best %.9f threads %d mean_os %.9g mean_ts %.9g\n", best, omp_get_max_threads(), sum_os / B, sum_ts / B);
    free(os_out); free(ts_out);
    return 0;
}
"""


def _consts(cfg) -> str:
    import numpy as np

    import ngmpc_jax as ng

    plant = ng.plant_from_config(cfg.plant)
    params = ng.params_from_config(cfg)
    d = ng.make_design(plant, params, ng.static_from_config(cfg))
    A, B, Ko, K = (np.asarray(x, np.float64) for x in (d.A, d.B.ravel(), d.K_obs, d.K_mpc))
    Ap, Bp, Cp = (np.asarray(x, np.float64) for x in (plant.Ap, plant.Bp.ravel(), plant.Cp.ravel()))
    if A.shape != (4, 4):
        raise SystemExit("c_loop: written for a 3rd-order plant (4 augmented states)")
    lines = []
    for i in range(4):
        for j in range(4):
            lines.append(f"#define A{i}{j} ((real){float(A[i, j])!r})")
        lines += [f"#define B{i} ((real){float(B[i])!r})", f"#define KO{i} ((real){float(Ko[i])!r})", f"#define KM{i} ((real){float(K[i])!r})"]
    for i in range(3):
        for j in range(3):
            lines.append(f"#define AP{i}{j} {float(Ap[i, j])!r}")
        lines += [f"#define BP{i} {float(Bp[i])!r}", f"#define CP{i} {float(Cp[i])!r}"]
    from ngmpc_jax.metrics import ss_window_samples

    lines += [f"#define KNL {float(params.k)!r}", f"#define EMAX ((real){float(params.e_max)!r})",
              f"#define UMIN ((real){float(cfg.mpc.u_min)!r})", f"#define UMAX ((real){float(cfg.mpc.u_max)!r})",
              f"#define TS {cfg.plant.Ts!r}", f"#define BAND {cfg.experiment.settling_band!r}",
              f"#define STROKE {cfg.plant.stroke_mm!r}", f"#define SS {ss_window_samples(cfg.plant.Ts, cfg.steps)}"]
    return "\n".join(lines)


def run_c_loop(config: str, batch: int, steps: int, repeats: int, dtype: str) -> dict:
    import ngmpc_jax as ng

    cfg = ng.load_config(config, [f"experiment.duration_s={steps * 0.01!r}"])
    src = SOURCE.replace("@REAL@", "float" if dtype == "float32" else "double").replace("@CONSTS@", _consts(cfg))
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        (d / "loop.c").write_text(src)
        cmd = ["gcc", "-std=c99", "-O3", "-march=native", "-ffast-math", "-fopenmp", "-D_POSIX_C_SOURCE=199309L", "loop.c", "-o", "loop", "-lm"]
        c = subprocess.run(cmd, cwd=d, capture_output=True, text=True)
        if c.returncode:
            raise SystemExit(f"c_loop: gcc failed: {c.stderr.strip()[:2000]}")
        env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", str(os.cpu_count() or 1))}
        p = subprocess.run([str(d / "loop"), str(batch), str(steps), str(repeats)], capture_output=True, text=True,
                           check=True, env=env)
    last = p.stdout.strip().splitlines()[-1].split()
    runs = [float(line.split()[1]) for line in p.stdout.splitlines() if line.startswith("run ")]
    import statistics

    med = statistics.median(runs)
    return {"benchmark": "c_loop", "scenario_steps_per_s": batch * steps / med, "batch": batch, "steps": steps,
            "dtype": dtype, "threads": int(last[3]), "median_s": med, "times_s": runs,
            "mean_overshoot_pct": float(last[5]), "mean_settling_s": float(last[7]), "compiler": " ".join(cmd)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.c_loop", description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=16384)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--config", default="configs/paper.toml")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    out = {**run_c_loop(args.config, args.batch, args.steps, args.repeats, args.dtype), **machine()}
    return emit(out, args.json, f"hand-written C loop: {out['scenario_steps_per_s']:.3g} scenario-steps/s "
                f"(B={args.batch}, T={args.steps}, {out['threads']} threads, {args.dtype}; median {out['median_s']:.3f} s)")


if __name__ == "__main__":
    sys.exit(main())
