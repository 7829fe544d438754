"""First-call (compile) time of the rollout and of the tuning step, each in a fresh process.

    python -m benchmarks.compile --json

``rollout``: ``ngmpc_jax.rollout`` of the paper's config (B = 3 distances, T = 2000,
float64) first call minus second call. ``tuning_step``: the jitted, vmapped
``make_step`` of ``ngmpc tune`` on the paper's problem (99 scenarios, 4 restarts, reverse
mode), first call minus second call. Prints one JSON line with both (s).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

from ._common import emit, machine

WHAT = ("rollout", "tuning_step")


def _one(what: str, config: str) -> dict:
    import time

    import jax

    import ngmpc_jax as ng

    cfg = ng.load_config(config)
    if what == "rollout":
        def call():
            r = ng.rollout(ng.LoopSpec.from_config(cfg, dtype="float64"), ng.params_from_config(cfg),
                           cfg.experiment.distances_mm, ng.plant_from_config(cfg.plant))
            jax.block_until_ready(r.metrics)
    else:
        from tuning.problem import make_problem
        from tuning.tune import optimiser_settings
        from tuning.tuner import gradient_mode, make_optimizer, make_step, n_numbers, restart_starts

        prob = make_problem(cfg, smooth=True)   # a gradient step: the options' smooth forms
        s = optimiser_settings(cfg)
        opt = make_optimizer(s)
        step = make_step(prob.loss, opt, gradient_mode(s.gradient, n_numbers(prob.theta0())), prob.certified)
        theta = restart_starts(prob.theta0(), s.restarts, s.restart_spread, 0)
        state = jax.vmap(opt.init)(theta)
        data = prob.data()

        def call():
            with jax.numpy_dtype_promotion("standard"):
                jax.block_until_ready(step(theta, state, data))
    t0 = time.perf_counter()
    call()
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    call()
    second = time.perf_counter() - t0
    return {"first_s": first, "second_s": second, "compile_s": first - second}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.compile", description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/paper.toml")
    ap.add_argument("--what", choices=WHAT, help=argparse.SUPPRESS)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.what:
        print(json.dumps(_one(args.what, args.config)))
        return 0
    out = {"benchmark": "compile", **machine()}
    for what in WHAT:
        p = subprocess.run([sys.executable, "-m", "benchmarks.compile", "--what", what, "--config", args.config],
                           capture_output=True, text=True, check=True)
        r = json.loads(p.stdout.strip().splitlines()[-1])
        out[f"{what}_compile_s"] = r["compile_s"]
        out[f"{what}_first_call_s"] = r["first_s"]
    return emit(out, args.json, f"compile: rollout {out['rollout_compile_s']:.2f} s, tuning step "
                f"{out['tuning_step_compile_s']:.2f} s (first call minus second, fresh processes)")


if __name__ == "__main__":
    sys.exit(main())
