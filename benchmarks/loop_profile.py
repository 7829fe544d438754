"""What XLA makes of the rollout's scanned body on this backend: kernels and work per sample.

    python -m benchmarks.loop_profile --json

Compiles one small rollout (``--batch`` scenarios, ``--steps`` samples, one device) with
``XLA_FLAGS=--xla_dump_to`` and reads the optimised HLO of the scan's while body (the one
holding the most loops, then the largest): how many ``(B,)``-array kernels (fusions) and
buffer copies it runs per sample, and the elementwise instructions inside those kernels (parameters, constants,
broadcasts, bitcasts and tuple accesses not counted), i.e. the work per scenario-step,
to compare with the ~80 operations of the C loop's body (``benchmarks/c_loop.py``). An
instruction that several kernels recompute is counted once per kernel: that duplication
is what the count is for. ``inner_loops`` gives the same per pass of each loop inside the
scanned body, at any depth (with ``--n-constrained`` above 1: the QP's run-at-most-once loop,
depth 1, and its search, depth 2; where the QP enumerates its active sets, ``n_constrained`` 2
or 3, the loop for the instances the enumeration leaves is depth 2 and the search depth 3),
which run only at the samples where some scenario needs them.

``--population P`` profiles the population evaluator's program instead
(:func:`tuning.population.batched_loss` on one device, a generation of ``P`` candidates on the
config's tuning batch): candidates ``vmap``-ed over scenarios that share their references, so
arrays of two batch axes meet arrays of one. Its scanned step is the innermost loop (the
checkpointed block of ``tuning.checkpoint_every`` samples), and the work per scenario-step is
per candidate and scenario. ``n_constrained`` 1 only there (no loop inside the step).
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import tempfile
from collections import Counter
from pathlib import Path

from ._common import emit


_WHILE_BODY = re.compile(r"while\(.*?body=%?([\w.\-]+)")
_NOT_WORK = re.compile(r"= \S+ (parameter|constant|broadcast|bitcast|get-tuple-element|tuple)\(")


def _computations(hlo: str) -> dict:
    """``{name: body text}`` of every computation in an HLO text dump."""
    return {m.group(1).lstrip("%"): m.group(2) for m in re.finditer(r"\n(%?[\w.\-]+) [^\n]*\{\n(.*?)\n\}", hlo, re.S)}


def scan_body_stats(hlo: str) -> dict:
    comps = _computations(hlo)
    bodies = [m.group(1) for m in _WHILE_BODY.finditer(hlo)]
    # the scan: the while body holding the most loops, at any depth, and among those the largest
    body = max(bodies, key=lambda b: (len(_nested(comps, b)), len(comps.get(b, ""))))
    out = _body_stats(comps, body)
    # loops inside the scanned body, at any depth (with n_constrained > 1 the QP's run-at-most-once
    # loop and the search inside it): work per pass, run only at the samples that need it
    out["inner_loops"] = [{"depth": depth, **{k: v for k, v in _body_stats(comps, b).items() if k != "op_counts"}}
                          for b, depth in _nested(comps, body)]
    return out


def innermost_body_stats(hlo: str) -> dict:
    """:func:`_body_stats` of the while body without loops inside that holds the most work."""
    comps = _computations(hlo)
    leaves = [b for b in _WHILE_BODY.findall(hlo) if not _WHILE_BODY.search(comps.get(b, ""))]
    stats = [_body_stats(comps, b) for b in leaves]
    out = max(stats, key=lambda x: x["ops_per_scenario_step"])
    out["inner_loops"] = []
    return out


def _nested(comps: dict, body: str, depth: int = 1) -> list:
    """``(body, depth)`` of every while loop inside ``body``, outer before inner."""
    out = []
    for b in _WHILE_BODY.findall(comps.get(body, "")):
        out += [(b, depth)] + _nested(comps, b, depth + 1)
    return out


def _body_stats(comps: dict, body: str) -> dict:
    fusions, copies, ops, per_kernel = 0, 0, Counter(), []
    for line in comps[body].splitlines():
        m = re.search(r"= (\S+) fusion\(.*?calls=%?([\w.\-]+)", line)
        if m and re.match(r"\w+\[\d+(,\d+)?\]", m.group(1)):
            ins = [x for x in comps.get(m.group(2), "").splitlines() if "=" in x and not _NOT_WORK.search(x)]
            fusions += 1
            per_kernel.append(len(ins))
            ops.update(o.group(1) for x in ins if (o := re.search(r"= \S+ ([a-z][\w\-]*)\(", x)))
        elif re.search(r"= \w+\[\d+\]\S* copy\(", line):
            copies += 1
    return {"kernels_per_sample": fusions, "copies_per_sample": copies, "ops_per_scenario_step": sum(per_kernel),
            "ops_per_kernel": per_kernel, "op_counts": dict(ops.most_common())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.loop_profile", description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--n-constrained", type=int, default=1)
    ap.add_argument("--config", default="configs/paper.toml")
    ap.add_argument("--population", type=int, default=0, metavar="P",
                    help="profile the population evaluator's program for a generation of P candidates instead")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.population and args.n_constrained != 1:
        ap.error("--population profiles n_constrained 1 only")
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["XLA_FLAGS"] = f"--xla_dump_to={tmp} --xla_force_host_platform_device_count=1"
        import jax
        import jax.numpy as jnp

        import ngmpc_jax as ng

        cfg = ng.load_config(args.config, [f"mpc.n_constrained={args.n_constrained}"])
        if args.population:
            stats = _population(cfg, args.population, Path(tmp))
            out = {"benchmark": "loop_profile", "population": args.population, "dtype": cfg.tuning.dtype,
                   "n_constrained": 1, "backend": jax.default_backend(), **stats}
            return emit(out, args.json, f"population step: {out['kernels_per_sample']} kernels, "
                        f"{out['ops_per_scenario_step']} elementwise ops per candidate-scenario-step")
        spec = ng.LoopSpec("ng-cmpc", ng.static_from_config(cfg), args.steps, cfg.plant.Ts, dtype=args.dtype, smooth=False)
        res = ng.rollout(spec, ng.params_from_config(cfg), jnp.linspace(5.0, cfg.plant.stroke_mm, args.batch),
                         ng.plant_from_config(cfg.plant))
        jax.block_until_ready(res.metrics)
        files = sorted(Path(tmp).glob("*rollout_jit*after_optimizations.txt"), key=lambda p: p.stat().st_size)
        if not files:
            raise SystemExit("loop_profile: XLA wrote no optimised HLO of rollout_jit")
        stats = scan_body_stats(files[-1].read_text())
    out = {"benchmark": "loop_profile", "batch": args.batch, "steps": args.steps, "dtype": args.dtype,
           "n_constrained": args.n_constrained, "backend": jax.default_backend(), **stats}
    return emit(out, args.json, f"scan body: {out['kernels_per_sample']} kernels and {out['copies_per_sample']} copies "
                f"per sample, {out['ops_per_scenario_step']} elementwise ops per scenario-step ({args.dtype})"
                + "".join(f"; inner loop {i + 1} (depth {x['depth']}): {x['kernels_per_sample']} kernels, "
                          f"{x['ops_per_scenario_step']} ops per pass" for i, x in enumerate(out["inner_loops"])))


def _population(cfg, P: int, tmp: Path) -> dict:
    import jax
    import numpy as np

    from tuning import population
    from tuning.problem import make_problem

    prob = make_problem(cfg)
    data, theta0 = prob.data(), prob.theta0()
    rng = np.random.default_rng(0)
    x0 = population.flatten(theta0)
    X = x0[None, :] + 0.1 * rng.standard_normal((P, x0.size))
    run = population.batched_loss(prob.loss, prob.certified, devices=jax.devices()[:1])
    jax.block_until_ready(run(population.unflatten(X, theta0), data))
    files = sorted(tmp.glob("*jit_local*after_optimizations.txt"), key=lambda p: p.stat().st_size)
    if not files:
        raise SystemExit("loop_profile: XLA wrote no optimised HLO of the population evaluator")
    return innermost_body_stats(files[-1].read_text())


if __name__ == "__main__":
    sys.exit(main())
