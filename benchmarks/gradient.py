"""One gradient of the tuning objective against one objective evaluation, and peak memory.

    python -m benchmarks.gradient --scenarios 4096 --steps 2000 --json

The tuning problem of the config (nominal plant and perturbed plants at every distance),
sized to about ``--scenarios`` step responses, one restart, one device. Each of ``loss``
(the objective alone), ``forward`` (``jax.jacfwd``, one tangent per tuned number) and
``reverse`` (``jax.value_and_grad``, with the tuner's checkpointed scan) runs in its own
process, so that its peak resident memory (``ru_maxrss``) is its own. The ratio of the
reverse pass to the objective is timed apart, in one more process that compiles both and then
alternates them (``--repeats`` rounds of one objective and one gradient): ``reverse_over_loss``
is the median of the rounds' ratios, so that both sides of every ratio ran in the same seconds
(the separate processes' medians, ``reverse_s / loss_s``, swung from 1.6x to 6.2x between runs
of the same code on a shared 2-core VM). Prints one JSON line with the median times, the
ratios to ``loss``, the peak memory in MB, and the cost of central finite differences
(``2 n_params`` evaluations) for comparison.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

from ._common import emit, machine

MODES = ("loss", "forward", "reverse")
PAIRED = "paired"  # loss and reverse alternated in one process


def _one(args) -> dict:
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=1"
    import resource
    import time

    import jax
    import numpy as np

    import ngmpc_jax as ng
    from tuning.problem import make_problem
    from tuning.tuner import n_numbers, value_and_grad

    cfg = ng.load_config(args.config, [f"experiment.duration_s={args.steps * 0.01!r}",
                                       f"tuning.checkpoint_every={args.checkpoint_every}"])
    n_plants = max(0, round(args.scenarios / len(cfg.experiment.distances_mm)) - 1)
    prob = make_problem(cfg, n_plants=n_plants, smooth=True)   # gradients: the options' smooth forms
    theta, data = prob.theta0(), prob.data()
    if args.mode == PAIRED:
        loss = jax.jit(lambda t, d: prob.loss(t, d)[0])
        grad = jax.jit(lambda t, d: value_and_grad(lambda x: prob.loss(x, d), "reverse")(t))
        jax.block_until_ready(loss(theta, data))
        jax.block_until_ready(grad(theta, data))
        rounds = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(loss(theta, data))
            t1 = time.perf_counter()
            jax.block_until_ready(grad(theta, data))
            t2 = time.perf_counter()
            rounds.append((t1 - t0, t2 - t1))
        ratios = [g / max(lo, 1e-12) for lo, g in rounds]
        return {"mode": PAIRED, "rounds_s": rounds, "ratios": ratios, "median_ratio": float(np.median(ratios))}
    if args.mode == "loss":
        f = jax.jit(lambda t, d: prob.loss(t, d)[0])
    else:
        f = jax.jit(lambda t, d: value_and_grad(lambda x: prob.loss(x, d), args.mode)(t))
    t0 = time.perf_counter()
    jax.block_until_ready(f(theta, data))
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(theta, data))
        times.append(time.perf_counter() - t0)
    return {"mode": args.mode, "median_s": float(np.median(times)), "times_s": times, "compile_s": compile_s,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "batch": prob.batch.size,
            "n_params": n_numbers(theta), "remat": prob.remat}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.gradient", description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--checkpoint-every", type=int, default=10, help="tuning.checkpoint_every (0: no checkpointing)")
    ap.add_argument("--config", default="configs/paper.toml")
    ap.add_argument("--mode", choices=MODES + (PAIRED,), help=argparse.SUPPRESS)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.mode:
        print(json.dumps(_one(args)))
        return 0
    res = {}
    for mode in MODES + (PAIRED,):
        cmd = [sys.executable, "-m", "benchmarks.gradient", "--mode", mode, "--scenarios", str(args.scenarios),
               "--steps", str(args.steps), "--repeats", str(args.repeats), "--config", args.config,
               "--checkpoint-every", str(args.checkpoint_every)]
        p = subprocess.run(cmd, capture_output=True, text=True, check=True)
        res[mode] = json.loads(p.stdout.strip().splitlines()[-1])
    n = res["loss"]["n_params"]
    out = {"benchmark": "gradient", "batch": res["loss"]["batch"], "steps": args.steps, "n_params": n,
           "checkpoint_every": res["reverse"]["remat"],
           **{f"{m}_s": res[m]["median_s"] for m in MODES}, **{f"{m}_peak_rss_mb": res[m]["peak_rss_mb"] for m in MODES},
           **{f"{m}_compile_s": res[m]["compile_s"] for m in MODES},
           "forward_over_loss": res["forward"]["median_s"] / res["loss"]["median_s"],
           "reverse_over_loss": res[PAIRED]["median_ratio"],
           "reverse_over_loss_rounds": res[PAIRED]["ratios"],
           "reverse_over_loss_separate": res["reverse"]["median_s"] / res["loss"]["median_s"],
           "central_differences_over_loss": 2 * n, **machine()}
    return emit(out, args.json, f"gradient ({out['batch']} scenarios x {args.steps} samples, {n} params): objective "
                f"{out['loss_s']:.3f} s, reverse {out['reverse_s']:.3f} s ({out['reverse_over_loss']:.2f}x, median of "
                f"{len(out['reverse_over_loss_rounds'])} alternated rounds; peak "
                f"{out['reverse_peak_rss_mb']:.0f} MB), forward {out['forward_s']:.3f} s ({out['forward_over_loss']:.2f}x, "
                f"peak {out['forward_peak_rss_mb']:.0f} MB); central differences would be {2 * n}x")


if __name__ == "__main__":
    sys.exit(main())
