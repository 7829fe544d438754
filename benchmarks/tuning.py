"""Tuner costs: one objective, its gradient in forward and reverse mode, and the whole ``ngmpc tune``.

    python -m benchmarks.tuning --json            # gradient modes on the paper's tuning batch
    python -m benchmarks.tuning --end-to-end --json   # also ngmpc tune configs/paper.toml, timed

prints one JSON line: ``loss_s`` (the objective alone), ``forward_s`` and ``reverse_s``
(value and gradient of all tuned numbers, per restart batch), their ratios to ``loss_s``,
``n_params``, ``batch``, ``restarts``, and with ``--end-to-end`` the time split of a full
tune (setup, compile, optimise, certify, held-out Monte Carlo, total, steps run). Medians
of ``--repeats`` calls after a warm-up call; compile times separately.
"""

from __future__ import annotations

import argparse
import sys
import time

from ._common import emit, force_host_devices, machine, median_time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.tuning", description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/paper.toml")
    ap.add_argument("--restarts", type=int, default=None, help="default: tuning.restarts")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--steps", type=int, default=None, help="experiment samples (default: the config's)")
    ap.add_argument("--end-to-end", action="store_true", help="also time a whole tune of the config")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    force_host_devices(None)

    import jax

    import ngmpc_jax as ng
    from tuning.problem import make_problem
    from tuning.tuner import n_numbers, restart_starts, value_and_grad

    cfg = ng.load_config(args.config)
    R = args.restarts or cfg.tuning.restarts
    prob = make_problem(cfg, steps=args.steps, smooth=True)   # gradients: the options' smooth forms
    data = prob.data()
    theta = restart_starts(prob.theta0(), R, cfg.tuning.restart_spread, cfg.tuning.seed)
    fns = {
        "loss": jax.jit(jax.vmap(lambda t, d: prob.loss(t, d)[0], in_axes=(0, None))),
        "forward": jax.jit(jax.vmap(lambda t, d: value_and_grad(lambda x: prob.loss(x, d), "forward")(t), in_axes=(0, None))),
        "reverse": jax.jit(jax.vmap(lambda t, d: value_and_grad(lambda x: prob.loss(x, d), "reverse")(t), in_axes=(0, None))),
    }
    out = {"benchmark": "tuning", "config": args.config, "n_params": n_numbers(prob.theta0()), "batch": prob.batch.size,
           "restarts": R, "steps": prob.steps, "devices": len(jax.devices()), **machine()}
    for name, fn in fns.items():
        t0 = time.perf_counter()
        jax.block_until_ready(fn(theta, data))
        out[f"{name}_compile_s"] = time.perf_counter() - t0
        med, times = median_time(lambda fn=fn: jax.block_until_ready(fn(theta, data)), args.repeats)
        out[f"{name}_s"] = med
        out[f"{name}_times_s"] = times
    out["forward_over_loss"] = out["forward_s"] / out["loss_s"]
    out["reverse_over_loss"] = out["reverse_s"] / out["loss_s"]
    out["forward_over_reverse"] = out["forward_s"] / out["reverse_s"]
    text = (f"tuning batch {prob.batch.size} scenarios x {prob.steps} samples x {R} restarts, {out['n_params']} params: "
            f"objective {out['loss_s'] * 1e3:.0f} ms, forward-mode gradient {out['forward_s'] * 1e3:.0f} ms "
            f"({out['forward_over_loss']:.2f}x), reverse-mode {out['reverse_s'] * 1e3:.0f} ms ({out['reverse_over_loss']:.2f}x)")
    if args.end_to_end:
        from tuning.tune import tune

        t0 = time.perf_counter()
        res = tune(cfg, progress=False)
        out["end_to_end_s"] = time.perf_counter() - t0
        out["end_to_end"] = res.timing
        text += f"; ngmpc tune end to end {out['end_to_end_s']:.1f} s ({res.timing})"
    return emit(out, args.json, text)


if __name__ == "__main__":
    sys.exit(main())
