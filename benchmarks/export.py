"""The generated C step (mean ns per call) and ``ngmpc verify`` (median s), from fresh exports.

    python -m benchmarks.export --json

exports ``configs/paper.toml`` as is (``n_constrained = 1``: the exact clip) and with
``n_constrained = 3`` and rate limits (the active-set QP), builds each controller with
``gcc -std=c99 -O2`` and times ``ngmpc_step`` over the test vectors, repeated ``--repeats``
times (``ngmpc_init`` before each pass), with ``clock_gettime``; then times
:func:`ngmpc_jax.gainfile.load` (everything ``ngmpc verify`` does). Prints one JSON line with
``c_ns_per_step`` and ``verify_s`` per case.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ._common import emit, machine

HARNESS = r"""
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "ngmpc_controller.h"
int main(int argc, char **argv) {
    FILE *f;
    int T, reps, i, rep;
    static double y[100000], r[100000];
    double sink = 0.0, ns;
    struct timespec t0, t1;
    ngmpc_state s;
    if (argc != 4) return 2;
    f = fopen(argv[1], "rb");
    T = atoi(argv[2]);
    reps = atoi(argv[3]);
    if (T > 100000) return 2;
    if (!f || fread(y, sizeof(double), (size_t)T, f) != (size_t)T || fread(r, sizeof(double), (size_t)T, f) != (size_t)T) return 1;
    fclose(f);
    clock_gettime(CLOCK_MONOTONIC, &t0);
    for (rep = 0; rep < reps; ++rep) {
        ngmpc_init(&s);
        for (i = 0; i < T; ++i) sink += ngmpc_step(&s, y[i], r[i]);
    }
    clock_gettime(CLOCK_MONOTONIC, &t1);
    ns = (double)(t1.tv_sec - t0.tv_sec) * 1e9 + (double)(t1.tv_nsec - t0.tv_nsec);
    printf("%.6f %.17g\n", ns / ((double)T * reps), sink);
    return 0;
}
"""

CASES = {"n_constrained=1": [], "n_constrained=3,rate": ["mpc.n_constrained=3", "mpc.du_min=-40.0", "mpc.du_max=40.0"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.export", description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/paper.toml")
    ap.add_argument("--repeats", type=int, default=200, help="passes over the test vectors")
    ap.add_argument("--verify-repeats", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    import numpy as np

    import ngmpc_jax as ng
    from ngmpc_jax.codegen import c_header, c_source
    from ngmpc_jax.export import gain_document
    from ngmpc_jax.gainfile import dumps, load

    out = {"benchmark": "export", "config": args.config, "repeats": args.repeats, "cases": {}, **machine()}
    lines = []
    for name, over in CASES.items():
        cfg = ng.load_config(args.config, over)
        doc = json.loads(dumps(gain_document(cfg, ng.params_from_config(cfg), version=ng.__version__)))
        with tempfile.TemporaryDirectory() as tmp:
            d = Path(tmp)
            (d / "gains.json").write_text(dumps({k: v for k, v in doc.items() if k != "sha256"}))
            (d / "ngmpc_controller.h").write_text(c_header(doc))
            (d / "ngmpc_controller.c").write_text(c_source(doc))
            (d / "bench.c").write_text(HARNESS)
            subprocess.run(["gcc", "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic", "-D_POSIX_C_SOURCE=199309L",
                            "bench.c", "ngmpc_controller.c", "-o", "bench", "-lm"], cwd=d, check=True)
            tv = doc["test_vectors"]
            T = len(tv["u_pwm"])
            (d / "vec.bin").write_bytes(np.asarray(tv["y_mm"], np.float64).tobytes() + np.asarray(tv["r_mm"], np.float64).tobytes())
            runs = []
            for _ in range(3):
                p = subprocess.run([str(d / "bench"), str(d / "vec.bin"), str(T), str(args.repeats)], capture_output=True,
                                   text=True, check=True)
                runs.append(float(p.stdout.split()[0]))
            times = []
            for _ in range(args.verify_repeats):
                t0 = time.perf_counter()
                load(d / "gains.json")
                times.append(time.perf_counter() - t0)
        out["cases"][name] = {"c_ns_per_step": statistics.median(runs), "c_ns_runs": runs,
                              "verify_s": statistics.median(times), "verify_times_s": times, "samples": T}
        lines.append(f"{name}: C step {statistics.median(runs):.0f} ns, verify {statistics.median(times) * 1e3:.0f} ms")
    return emit(out, args.json, "; ".join(lines))


if __name__ == "__main__":
    sys.exit(main())
