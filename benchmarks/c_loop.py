"""The nominal NG-CMPC loop as hand-optimised C: the near-hardware yardstick.

    python -m benchmarks.c_loop --batch 16384 --steps 2000 --json
    python -m benchmarks.c_loop --batch 16384 --steps 2000 --dtype float64 --json

Generates C for the loop of :mod:`ngmpc_jax.controller` with ``n_constrained = 1`` (the
clip), the nominal plant in double (as the JAX rollout simulates it) and the controller in
``--dtype``, with every exact metric of ``rollout(..., smooth=False)`` streamed (10-90 %
crossings, last sample outside the band, maximum, steady-state error and the window's
max/min, max |u|). Written the way a performance engineer would for this CPU: structure
of arrays over the whole batch (64-byte aligned), ``#pragma omp parallel for`` over
blocks of 256 scenarios (21 KB of loop state in float32, 35 KB in float64), in each block the time loop around an ``#pragma omp simd``
loop over the block's scenarios (branch-free selects, ``coshf``/``cosh`` from glibc's
libmvec, which ``-ffast-math`` lets gcc call with whole vectors), compiled with
``gcc -O3 -march=native -mprefer-vector-width=512 -ffast-math -fopenmp``.

The yardstick checks itself: gcc's ``-fopt-info-vec`` report is parsed and the JSON says
whether the per-scenario loop was vectorised (``vectorised``, ``vector_bytes``) and which
SIMD ``cosh`` the binary calls (``simd_cosh``). ``--dense`` reads every matrix and gain at
run time (no zero or one of the design folded into the code, as the JAX rollout, whose
design is an argument); the default folds them into constants, the stronger program.

Prints one JSON line with ``scenario_steps_per_s`` (median of ``--repeats`` timed runs
after one untimed warm-up), ``threads``, the batch means of overshoot and settling time
(``-1`` for never settled), and the vectorisation report.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from ._common import emit, machine

NB = 256  # scenarios per block: 256 x 84 bytes of loop state in float32 (21 KB), 140 in float64 (35 KB)

SOURCE = r"""
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include <omp.h>
typedef @REAL@ real;
#define RABS @ABS@
#define RMIN @MIN@
#define RMAX @MAX@
#define RCOSH @COSH@
#define NB @NB@
#define BIG ((real)1e30)
@CONSTS@

static void loop(int B, int T, const real *restrict cm, const double *restrict cd,
                 double *restrict x0, double *restrict x1, double *restrict x2,
                 real *restrict h0, real *restrict h1, real *restrict h2, real *restrict h3, real *restrict up,
                 const real *restrict r, real *restrict yprev, real *restrict t10, real *restrict t90,
                 int *restrict last, real *restrict ymax, real *restrict ess, real *restrict umax,
                 real *restrict ssmax, real *restrict ssmin) {
    int b0;
    (void)cm; (void)cd;
    #pragma omp parallel for schedule(static)
    for (b0 = 0; b0 < B; b0 += NB) {
        const int e0 = (B - b0) < NB ? B : b0 + NB;
        int k, j;
        for (k = 0; k < T; ++k) {
            const real kf = (real)k;
            const int in_ss = k >= T - SS, first = k == 0;
            /* MAIN_LOOP_BEGIN */
            #pragma omp simd
            for (j = b0; j < e0; ++j) {
                const double yd = CP0 * x0[j] + CP1 * x1[j] + CP2 * x2[j];
                const real y = (real)yd, rj = r[j], e = h3[j] - rj, upj = up[j];
                const real g = RCOSH(KNL * RMIN(RMAX(e, -EMAX), EMAX));
                real du = -(KM0 * h0[j] + KM1 * h1[j] + KM2 * h2[j] + KM3 * (g * e));
                real u, inn, n0, n1, n2, n3, err, aerr, lev, dy, fr, yp;
                double ud, nx0, nx1, nx2;
                du = RMIN(RMAX(du, UMIN - upj), UMAX - upj);
                u = upj + du;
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
                /* the exact metrics of ngmpc_jax.metrics.metrics_update (smooth=False) */
                err = y - rj;
                aerr = RABS(err);
                yp = yprev[j];
                dy = y - yp;
                lev = (real)0.1 * rj;
                fr = dy > 0 ? (lev - yp) / dy : 0;
                t10[j] = (t10[j] < 0 && y >= lev) ? (first ? 0 : (kf - 1 + fr) * (real)TS) : t10[j];
                lev = (real)0.9 * rj;
                fr = dy > 0 ? (lev - yp) / dy : 0;
                t90[j] = (t90[j] < 0 && y >= lev) ? (first ? 0 : (kf - 1 + fr) * (real)TS) : t90[j];
                last[j] = aerr > (real)BAND * rj ? k : last[j];
                ymax[j] = RMAX(ymax[j], y);
                ess[j] += in_ss ? aerr : 0;
                umax[j] = RMAX(umax[j], RABS(u));
                ssmax[j] = in_ss ? RMAX(ssmax[j], y) : ssmax[j];
                ssmin[j] = in_ss ? RMIN(ssmin[j], y) : ssmin[j];
                yprev[j] = y;
            }
            /* MAIN_LOOP_END */
        }
    }
}

int main(int argc, char **argv) {
    int B, T, reps, rep, i;
    size_t n;
    double sum_os = 0.0, sum_ts = 0.0;
    real *cm; double *cd;
    double *x0, *x1, *x2;
    real *h0, *h1, *h2, *h3, *up, *r, *yprev, *t10, *t90, *ymax, *ess, *umax, *ssmax, *ssmin;
    int *last;
    if (argc != 4 && argc != 5) return 2;
    B = atoi(argv[1]); T = atoi(argv[2]); reps = atoi(argv[3]);
    n = (size_t)B;
#define AL(t) (t *)aligned_alloc(64, ((n * sizeof(t) + 63) / 64) * 64)
    x0 = AL(double); x1 = AL(double); x2 = AL(double);
    h0 = AL(real); h1 = AL(real); h2 = AL(real); h3 = AL(real); up = AL(real); r = AL(real);
    yprev = AL(real); t10 = AL(real); t90 = AL(real); ymax = AL(real); ess = AL(real); umax = AL(real);
    ssmax = AL(real); ssmin = AL(real); last = AL(int);
    cm = malloc(sizeof(real) * (NCM + 1)); cd = malloc(sizeof(double) * (NCD + 1));
    for (i = 0; i < NCM; ++i) cm[i] = (real)CMV[i];  /* volatile source: never folded */
    for (i = 0; i < NCD; ++i) cd[i] = CDV[i];
    for (rep = 0; rep <= reps; ++rep) {  /* rep 0: untimed warm-up */
        struct timespec t0, t1;
        #pragma omp parallel for schedule(static)
        for (i = 0; i < B; ++i) {
            x0[i] = x1[i] = x2[i] = 0.0;
            h0[i] = h1[i] = h2[i] = h3[i] = up[i] = 0;
            r[i] = (real)(5.0 + (STROKE - 5.0) * (B > 1 ? (double)i / (double)(B - 1) : 0.0));
            yprev[i] = 0; t10[i] = -1; t90[i] = -1; last[i] = -1; ymax[i] = -BIG; ess[i] = 0; umax[i] = 0;
            ssmax[i] = -BIG; ssmin[i] = BIG;
        }
        clock_gettime(CLOCK_MONOTONIC, &t0);
        loop(B, T, cm, cd, x0, x1, x2, h0, h1, h2, h3, up, r, yprev, t10, t90, last, ymax, ess, umax, ssmax, ssmin);
        clock_gettime(CLOCK_MONOTONIC, &t1);
        if (rep) printf("run %.9f\n", (double)(t1.tv_sec - t0.tv_sec) + 1e-9 * (double)(t1.tv_nsec - t0.tv_nsec));
    }
    for (i = 0; i < B; ++i) {
        double osv = ((double)ymax[i] - (double)r[i]) / (double)r[i] * 100.0;
        sum_os += osv > 0 ? osv : 0.0;
        sum_ts += last[i] >= T - 1 ? -1.0 : (last[i] + 1) * TS;
    }
    if (argc == 5) {  /* per scenario: rise, settling, overshoot, e_ss, max|u|, peak-to-peak (nan: never) */
        FILE *f = fopen(argv[4], "wb");
        if (!f) return 3;
        for (i = 0; i < B; ++i) {
            double ri = r[i], osv = ((double)ymax[i] - ri) / ri * 100.0;
            double m[6];
            m[0] = (t10[i] >= 0 && t90[i] >= 0) ? (double)t90[i] - (double)t10[i] : NAN;
            m[1] = last[i] >= T - 1 ? NAN : (last[i] + 1) * TS;
            m[2] = osv > 0 ? osv : 0.0;
            m[3] = (double)ess[i] / SS;
            m[4] = umax[i];
            m[5] = (double)ssmax[i] - (double)ssmin[i];
            fwrite(m, sizeof(double), 6, f);
        }
        fclose(f);
    }
    printf("threads %d mean_os %.17g mean_ts %.17g\n", omp_get_max_threads(), sum_os / B, sum_ts / B);
    return 0;
}
"""

# The loop's arrays, as the per-scenario loop reads (r) and writes (w) them: its memory traffic per
# scenario-step, all of it within one block of NB scenarios (the JAX rollout's kernels pass theirs
# through memory, benchmarks/loop_profile.py counts them).
ARRAYS = {"double": {"x0": "rw", "x1": "rw", "x2": "rw"},
          "real": {"h0": "rw", "h1": "rw", "h2": "rw", "h3": "rw", "up": "rw", "r": "r", "yprev": "rw",
                   "t10": "rw", "t90": "rw", "ymax": "rw", "ess": "rw", "umax": "rw", "ssmax": "rw",
                   "ssmin": "rw"},
          "int": {"last": "rw"}}


def state_bytes(dtype: str) -> int:
    """Bytes per scenario-step the C loop reads and writes (:data:`ARRAYS`)."""
    size = {"double": 8, "real": 4 if dtype == "float32" else 8, "int": 4}
    return sum(size[t] * len(mode) for t, arrays in ARRAYS.items() for mode in arrays.values())


FLAGS = ["-std=gnu11", "-O3", "-march=native", "-mprefer-vector-width=512", "-ffast-math", "-fopenmp"]
METRICS = ("rise_time_s", "settling_time_s", "overshoot_pct", "steady_state_error_mm", "max_abs_u_pwm",
           "peak_to_peak_mm")


def _consts(cfg, steps: int, dense: bool) -> str:
    """``#define``s of the design: literals, or (``dense``) loads from arrays filled at run time."""
    import numpy as np

    import ngmpc_jax as ng
    from ngmpc_jax.metrics import ss_window_samples

    plant = ng.plant_from_config(cfg.plant)
    params = ng.params_from_config(cfg)
    d = ng.make_design(plant, params, ng.static_from_config(cfg))
    A, B, Ko, K = (np.asarray(x, np.float64) for x in (d.A, d.B.ravel(), d.K_obs, d.K_mpc))
    Ap, Bp, Cp = (np.asarray(x, np.float64) for x in (plant.Ap, plant.Bp.ravel(), plant.Cp.ravel()))
    if A.shape != (4, 4) or Ap.shape != (3, 3):
        raise SystemExit("c_loop: written for a 3rd-order plant (4 augmented states)")
    ctrl = [(f"A{i}{j}", A[i, j]) for i in range(4) for j in range(4)]
    ctrl += [(f"{n}{i}", v[i]) for n, v in (("B", B), ("KO", Ko), ("KM", K)) for i in range(4)]
    ctrl += [("KNL", params.k), ("EMAX", params.e_max)]
    pl = [(f"AP{i}{j}", Ap[i, j]) for i in range(3) for j in range(3)]
    pl += [(f"{n}{i}", v[i]) for n, v in (("BP", Bp), ("CP", Cp)) for i in range(3)]
    lines = []
    for idx, (name, v) in enumerate(ctrl):
        lines.append(f"#define {name} (cm[{idx}])" if dense else f"#define {name} ((real){float(v)!r})")
    for idx, (name, v) in enumerate(pl):
        lines.append(f"#define {name} (cd[{idx}])" if dense else f"#define {name} ({float(v)!r})")
    lines += [f"#define NCM {len(ctrl)}", f"#define NCD {len(pl)}",
              "static volatile double CMV[] = {" + ", ".join(repr(float(v)) for _, v in ctrl) + "};",
              "static volatile double CDV[] = {" + ", ".join(repr(float(v)) for _, v in pl) + "};",
              f"#define UMIN ((real){float(cfg.mpc.u_min)!r})", f"#define UMAX ((real){float(cfg.mpc.u_max)!r})",
              f"#define TS {float(cfg.plant.Ts)!r}", f"#define BAND {float(cfg.experiment.settling_band)!r}",
              f"#define STROKE {float(cfg.plant.stroke_mm)!r}", f"#define SS {ss_window_samples(cfg.plant.Ts, steps)}"]
    return "\n".join(lines)


def source(config: str, steps: int, dtype: str, dense: bool = False) -> str:
    """The generated C program (``dtype`` of the controller; the plant is always double)."""
    import ngmpc_jax as ng

    cfg = ng.load_config(config)
    f = dtype == "float32"
    subs = {"@REAL@": "float" if f else "double", "@ABS@": "fabsf" if f else "fabs", "@MIN@": "fminf" if f else "fmin",
            "@MAX@": "fmaxf" if f else "fmax", "@COSH@": "coshf" if f else "cosh", "@NB@": str(NB),
            "@CONSTS@": _consts(cfg, steps, dense)}
    src = SOURCE
    for k, v in subs.items():
        src = src.replace(k, v)
    return src


def vectorisation(src: str, report: str, binary: bytes) -> dict:
    """What gcc's ``-fopt-info-vec`` report says about the per-scenario loop (between the
    MAIN_LOOP markers of ``src``), and which libmvec ``cosh`` the binary calls."""
    lines = src.splitlines()
    begin = next(i for i, s in enumerate(lines, 1) if "MAIN_LOOP_BEGIN" in s)
    end = next(i for i, s in enumerate(lines, 1) if "MAIN_LOOP_END" in s)
    inside = [(s, m) for s in report.splitlines() if (m := re.match(r"\S*loop\.c:(\d+):\d+: ", s))
              and begin < int(m.group(1)) < end]
    widths = [int(w.group(1)) for s, _ in inside if (w := re.search(r"optimized: loop vectorized using (\d+) byte", s))]
    cosh = sorted({s.decode() for s in re.findall(rb"_ZGV[a-z]N\d+v_coshf?", binary)})
    return {"vectorised": bool(widths), "vector_bytes": max(widths, default=0), "simd_cosh": cosh,
            "gcc_vec_report": [s for s, _ in inside]}


def compile_loop(d: Path, src: str) -> tuple[Path, dict, list[str]]:
    (d / "loop.c").write_text(src)
    cmd = ["gcc", *FLAGS, "-fopt-info-vec-optimized=vec.txt", "loop.c", "-o", "loop", "-lm"]
    c = subprocess.run(cmd, cwd=d, capture_output=True, text=True)
    if c.returncode:
        raise SystemExit(f"c_loop: gcc failed: {c.stderr.strip()[:2000]}")
    vec = vectorisation(src, (d / "vec.txt").read_text(), (d / "loop").read_bytes())
    return d / "loop", vec, cmd


def run_c_loop(config: str, batch: int, steps: int, repeats: int, dtype: str, dense: bool = False,
               per_scenario: bool = False) -> dict:
    """Compile and run; with ``per_scenario`` the result also holds each exact metric as a
    ``(batch,)`` float64 array under ``"metrics"`` (``nan`` for never, as :class:`StepMetrics`)."""
    src = source(config, steps, dtype, dense)
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        exe, vec, cmd = compile_loop(d, src)
        env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", str(os.cpu_count() or 1))}
        argv = [str(exe), str(batch), str(steps), str(repeats)] + ([str(d / "m.bin")] if per_scenario else [])
        p = subprocess.run(argv, capture_output=True, text=True, check=True, env=env)
        per = None
        if per_scenario:
            import numpy as np

            m = np.fromfile(d / "m.bin", np.float64).reshape(batch, 6)
            per = {name: m[:, i] for i, name in enumerate(METRICS)}
    last = p.stdout.strip().splitlines()[-1].split()
    runs = [float(line.split()[1]) for line in p.stdout.splitlines() if line.startswith("run ")]
    med = statistics.median(runs)
    out = {"benchmark": "c_loop", "scenario_steps_per_s": batch * steps / med, "batch": batch, "steps": steps,
           "dtype": dtype, "dense": dense, "threads": int(last[1]), "median_s": med, "times_s": runs,
           "mean_overshoot_pct": float(last[3]), "mean_settling_s": float(last[5]), "block": NB,
           "state_bytes_per_scenario_step": state_bytes(dtype), **vec,
           "compiler": " ".join(cmd)}
    if per is not None:
        out["metrics"] = per
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.c_loop", description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=16384)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--dense", action="store_true", help="read the design's matrices at run time (fold nothing)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--config", default="configs/paper.toml")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    out = {**run_c_loop(args.config, args.batch, args.steps, args.repeats, args.dtype, args.dense), **machine()}
    vec = f"vectorised, {out['vector_bytes']}-byte vectors" if out["vectorised"] else "NOT vectorised"
    return emit(out, args.json, f"C loop: {out['scenario_steps_per_s']:.3g} scenario-steps/s "
                f"(B={args.batch}, T={args.steps}, {out['threads']} threads, {args.dtype}"
                f"{', dense' if args.dense else ''}; median {out['median_s']:.3f} s; "
                f"per-scenario loop {vec}, cosh {'/'.join(out['simd_cosh']) or 'scalar'})")


if __name__ == "__main__":
    sys.exit(main())
