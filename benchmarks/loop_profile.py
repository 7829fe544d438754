"""What XLA makes of the rollout's scanned body on this backend: kernels and work per sample.

    python -m benchmarks.loop_profile --json

Compiles one small rollout (``--batch`` scenarios, ``--steps`` samples, one device) with
``XLA_FLAGS=--xla_dump_to`` and reads the optimised HLO of the scan's while body (the one
holding the most loops, then the largest): how many ``(B,)``-array kernels (fusions) and
buffer copies it runs per sample, the elementwise instructions inside those kernels whose result
has the batch as a dimension (parameters, constants, broadcasts, bitcasts, tuple accesses and
the kernels' scalar reads of the design not counted), i.e. the work per scenario-step, to
compare with the C loop's body (``benchmarks/c_loop.py``: about 130 operations per scenario,
cosh one call), and the bytes per scenario the kernels and copies read and write. An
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

``--gradient`` compiles the tuning objective and its reverse-mode gradient as
``benchmarks.gradient`` times them (``--scenarios``, ``--steps``, ``--checkpoint-every``) and
counts the work per scenario-step of each: the objective's scan body against the gradient's
loops (the forward scan that stores one carry per checkpointed block, the block recomputed with
its residuals stored, the transposed block, and the per-block step of the backward scan, divided
by the block's length), with the gradient over the objective in ops, kernels and bytes: the
arithmetic the timed ratio cannot beat, and what it pays on top.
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
_NOT_WORK = re.compile(r"= (?:\(.*?\)|\S+) (parameter|constant|broadcast|bitcast|get-tuple-element|tuple)\(")


def _computations(hlo: str) -> dict:
    """``{name: body text}`` of every computation in an HLO text dump."""
    return {m.group(1).lstrip("%"): m.group(2) for m in re.finditer(r"\n(%?[\w.\-]+) [^\n]*\{\n(.*?)\n\}", hlo, re.S)}


def scan_body_stats(hlo: str) -> dict:
    comps = _computations(hlo)
    bodies = [m.group(1) for m in _WHILE_BODY.finditer(hlo)]
    # the scan: the while body holding the most loops, at any depth, and among those the largest
    body = max(bodies, key=lambda b: (len(_nested(comps, b)), len(comps.get(b, ""))))
    batch = batch_of(comps[body])
    out = _body_stats(comps, body, batch)
    # loops inside the scanned body, at any depth (with n_constrained > 1 the QP's run-at-most-once
    # loop and the search inside it): work per pass, run only at the samples that need it
    out["inner_loops"] = [{"depth": depth, **{k: v for k, v in _body_stats(comps, b, batch).items() if k != "op_counts"}}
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


_BYTES = {"pred": 1, "s8": 1, "u8": 1, "s16": 2, "u16": 2, "f16": 2, "bf16": 2, "s32": 4, "u32": 4, "f32": 4,
          "s64": 8, "u64": 8, "f64": 8}


def _shape(t: str):
    """``(element type, dims)`` of an HLO array type such as ``f32[10,1032]{1,0}``, or ``None``."""
    m = re.match(r"(\w+)\[([\d,]*)\]", t)
    return (m.group(1), [int(d) for d in m.group(2).split(",") if d]) if m else None


def _types(t: str) -> list:
    """The array types of an HLO result type: itself, or a tuple's elements."""
    return re.findall(r"\w+\[[\d,]*\]", t) if t.startswith("(") else [t]


def _bytes(t: str, batch: int, one_sample: bool = False) -> int:
    """Bytes per scenario of an HLO array type (tuples summed): element size times the
    elements per scenario (all of them over the batch; with ``one_sample`` those after the
    batch dimension only, for a ``(T, B)`` stack that a kernel reads or writes one sample of);
    0 for an array without the batch dimension (scalars, the design's small matrices)."""
    total = 0
    for x in _types(t):
        sh = _shape(x)
        if not sh or batch not in sh[1]:
            continue
        dims = sh[1]
        n = 1
        for d in (dims[dims.index(batch) + 1:] if one_sample else dims):
            n *= d
        total += _BYTES.get(sh[0], 0) * (n if one_sample else n // batch)
    return total


def _is_per_scenario(line: str, batch: int) -> bool:
    """Whether an instruction's result has the batch as a dimension: work done for every
    scenario, not once per kernel (a scalar slice of the design's gains)."""
    m = re.search(r"= (\(.*?\)|\w+\[[\d,]*\])", line)
    return bool(m) and any((sh := _shape(x)) and batch in sh[1] for x in _types(m.group(1)))


def _kernel_bytes(fused: str, result: str, operand_types: list, batch: int) -> int:
    """Bytes per scenario a kernel reads and writes: its result (one sample of a stack it
    updates in place with a dynamic-update-slice) and each operand (one sample of a stack it
    reads only through dynamic-slice; nothing for the buffer a dynamic-update-slice updates in
    place, which is the result's own memory)."""
    lines = fused.splitlines()
    root = next((x for x in lines if x.lstrip().startswith("ROOT ")), "")
    dus_root = " dynamic-update-slice(" in root
    params = {}
    for x in lines:
        m = re.match(r"\s*(%[\w.\-]+) = \S+ parameter\((\d+)\)", x)
        if m:
            params[int(m.group(2))] = m.group(1)
    aliased = None
    if dus_root:
        first = re.search(r"dynamic-update-slice\((%[\w.\-]+)", root)
        aliased = first.group(1) if first else None
    moved = _bytes(result, batch, one_sample=dus_root)
    for i, t in enumerate(operand_types):
        name = params.get(i)
        if name is not None and name == aliased:
            continue
        uses = [x for x in lines if name and re.search(re.escape(name) + r"\b(?![\w.\-])", x.split("=", 1)[-1])]
        sliced = bool(uses) and all(re.search(r" dynamic-slice\(" + re.escape(name) + r"\b", x) for x in uses)
        moved += _bytes(t, batch, one_sample=sliced)
    return moved


def batch_of(hlo_body: str) -> int:
    """The batch of a loop body: its most common 1-D array length (0 for none)."""
    c = Counter(int(b.group(1)) for b in re.finditer(r"= \w+\[(\d+)\]\{0\} ", hlo_body))
    return c.most_common(1)[0][0] if c else 0


def _body_stats(comps: dict, body: str, batch: int | None = None) -> dict:
    """Kernels, copies and elementwise work per pass of ``body``, and the bytes per scenario its
    kernels and copies read and write in memory (each kernel's operands and result: what
    passes between kernels through the caches, where a C loop keeps it in registers). Only
    kernels and copies that touch the ``batch`` (default: :func:`batch_of` the body) count."""
    lines = comps[body].splitlines()
    if batch is None:
        batch = batch_of(comps[body])
    types = {d.group(1): d.group(2) for x in lines
             if (d := re.match(r"\s*(?:ROOT )?(%[\w.\-]+) = (\(.*?\)|\S+) ", x))}
    fusions, copies, moved, ops, per_kernel = 0, 0, 0, Counter(), []
    for line in lines:
        m = re.search(r"= (\(.*?\)|\S+) fusion\((.*?)\), kind=.*?calls=%?([\w.\-]+)", line)
        c = re.search(r"= (\w+\[[\d,]*\]\S*) copy\((%[\w.\-]+)\)", line)
        if m:
            operands = [types.get(o, "") for o in re.findall(r"%[\w.\-]+", m.group(2))]
            if not batch or not any(_bytes(t, batch) for t in [m.group(1)] + operands):
                continue  # not the scenarios' work (the design's, a counter's)
            fused = comps.get(m.group(3), "")
            ins = [x for x in fused.splitlines()
                   if "=" in x and not _NOT_WORK.search(x) and _is_per_scenario(x, batch)]
            fusions += 1
            per_kernel.append(len(ins))
            ops.update(o.group(1) for x in ins if (o := re.search(r"= \S+ ([a-z][\w\-]*)\(", x)))
            moved += _kernel_bytes(fused, m.group(1), operands, batch)
        elif c and batch and _bytes(c.group(1), batch):
            copies += 1
            moved += 2 * _bytes(c.group(1), batch)
    return {"kernels_per_sample": fusions, "copies_per_sample": copies, "ops_per_scenario_step": sum(per_kernel),
            "bytes_per_scenario_step": moved, "ops_per_kernel": per_kernel, "op_counts": dict(ops.most_common())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.loop_profile", description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--n-constrained", type=int, default=1)
    ap.add_argument("--config", default="configs/paper.toml")
    ap.add_argument("--population", type=int, default=0, metavar="P",
                    help="profile the population evaluator's program for a generation of P candidates instead")
    ap.add_argument("--gradient", action="store_true",
                    help="profile the tuning objective against its reverse-mode gradient instead")
    ap.add_argument("--scenarios", type=int, default=4096, help="with --gradient: as benchmarks.gradient")
    ap.add_argument("--checkpoint-every", type=int, default=10, help="with --gradient: tuning.checkpoint_every")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if (args.population or args.gradient) and args.n_constrained != 1:
        ap.error("--population and --gradient profile n_constrained 1 only")
    if args.population and args.gradient:
        ap.error("--population or --gradient, not both")
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["XLA_FLAGS"] = f"--xla_dump_to={tmp} --xla_force_host_platform_device_count=1"
        import jax
        import jax.numpy as jnp

        import ngmpc_jax as ng

        cfg = ng.load_config(args.config, [f"mpc.n_constrained={args.n_constrained}"])
        if args.gradient:
            out = {"benchmark": "loop_profile", "gradient": True, "backend": jax.default_backend(),
                   **_gradient(args)}
            return emit(out, args.json, f"gradient / objective per scenario-step: {out['ops_ratio']:.2f}x the "
                        f"elementwise ops ({out['gradient']['ops_per_scenario_step']:.0f} / "
                        f"{out['objective']['ops_per_scenario_step']:.0f}), {out['kernels_ratio']:.2f}x the kernels "
                        f"({out['gradient']['kernels_per_sample']:.1f} / {out['objective']['kernels_per_sample']:.1f}), "
                        f"{out['bytes_ratio']:.2f}x the bytes moved")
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


def _gradient(args) -> dict:
    """The objective's and the reverse-mode gradient's loops, as :mod:`benchmarks.gradient` builds them."""
    import jax

    import ngmpc_jax as ng
    from tuning.problem import make_problem
    from tuning.tuner import value_and_grad

    cfg = ng.load_config(args.config, [f"experiment.duration_s={args.steps * 0.01!r}",
                                       f"tuning.checkpoint_every={args.checkpoint_every}"])
    n_plants = max(0, round(args.scenarios / len(cfg.experiment.distances_mm)) - 1)
    prob = make_problem(cfg, n_plants=n_plants, smooth=True)
    theta, data = prob.theta0(), prob.data()
    loss = jax.jit(lambda t, d: prob.loss(t, d)[0])
    grad = jax.jit(lambda t, d: value_and_grad(lambda x: prob.loss(x, d), "reverse")(t))

    def loops(fn):
        """Every while loop of ``fn``'s optimised program with its passes per sample: its trip
        count times those of the loops it runs inside, over the steps (a checkpointed block's
        inner loop once per sample, the scan over blocks once per block)."""
        hlo = fn.lower(theta, data).compile().as_text()
        comps = _computations(hlo)
        bodies = list(dict.fromkeys(_WHILE_BODY.findall(hlo)))
        parent = {c: b for b in bodies for c in _WHILE_BODY.findall(comps.get(b, ""))}
        trips = {}
        for b in bodies:
            t = re.search(r"body=%?" + re.escape(b) + r",.*?known_trip_count\":\{\"n\":\"(\d+)", hlo)
            trips[b] = int(t.group(1)) if t else None

        def passes(b):
            n = trips[b]
            return None if n is None else n * (passes(parent[b]) if b in parent else 1)

        return comps, [(b, passes(b)) for b in bodies]

    # the batch: the objective's scan body (the loop with the most per-scenario arrays)
    comps_l, loops_l = loops(loss)
    batch = max((batch_of(comps_l[b]) for b, _ in loops_l), default=0)
    per_sample = {"kernels_per_sample": 0.0, "ops_per_scenario_step": 0.0, "bytes_per_scenario_step": 0.0}

    def tally(comps, found):
        total, parts = dict(per_sample), []
        for b, n in found:
            st = _body_stats(comps, b, batch)
            if n is None or not st["kernels_per_sample"] and not st["copies_per_sample"]:
                continue   # no per-scenario work (the design's Laguerre recursions, the observer's poles)
            w = n / args.steps
            parts.append({k: st[k] for k in per_sample} | {"passes_per_sample": w})
            for k in per_sample:
                total[k] += w * st[k]
        return total, parts

    lo, _ = tally(comps_l, loops_l)
    gr, parts = tally(*loops(grad))
    ratio = lambda k: gr[k] / lo[k] if lo[k] else float("nan")  # noqa: E731
    return {"scenarios": prob.batch.size, "steps": args.steps, "checkpoint_every": prob.remat,
            "dtype": cfg.tuning.dtype, "batch": batch, "objective": lo, "gradient": gr, "gradient_loops": parts,
            "ops_ratio": ratio("ops_per_scenario_step"), "kernels_ratio": ratio("kernels_per_sample"),
            "bytes_ratio": ratio("bytes_per_scenario_step")}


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
    out = innermost_body_stats(files[-1].read_text())
    # (P, B) arrays count P elements per scenario: the bytes per candidate-scenario, as the ops
    out["bytes_per_scenario_step"] = out["bytes_per_scenario_step"] / P
    return out


if __name__ == "__main__":
    sys.exit(main())
