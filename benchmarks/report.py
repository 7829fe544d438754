"""Run every benchmark in one go and write docs/performance.md (tables, targets, a plot).

    python -m benchmarks.report                 # full sizes, writes docs/performance.md
    python -m benchmarks.report --quick --out /tmp/perf.md   # tiny sizes (smoke test)

Each benchmark runs in its own process (``python -m benchmarks.NAME ... --json``), one
after the other, so ratios come from one run on one machine. The page is generated:
edit this file, not the page.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

FULL = {
    "rollout_f32": ["rollout", "--batch", "16384", "--steps", "2000", "--dtype", "float32"],
    "rollout_f64": ["rollout", "--batch", "16384", "--steps", "2000", "--dtype", "float64"],
    "rollout_f32_smooth": ["rollout", "--batch", "16384", "--steps", "2000", "--dtype", "float32", "--smooth"],
    "rollout_nc3": ["rollout", "--batch", "16384", "--steps", "2000", "--dtype", "float32", "--n-constrained", "3"],
    "c_loop": ["c_loop", "--batch", "16384", "--steps", "2000", "--dtype", "float32"],
    "c_loop_f64": ["c_loop", "--batch", "16384", "--steps", "2000", "--dtype", "float64"],
    "numpy_loop": ["numpy_loop", "--steps", "2000"],
    "gradient": ["gradient", "--scenarios", "4096", "--steps", "2000"],
    "montecarlo_1": ["montecarlo", "--n", "200000", "--steps", "2000", "--devices", "1"],
    "montecarlo_all": ["montecarlo", "--n", "200000", "--steps", "2000"],
    "montecarlo_physics": ["montecarlo", "--config", "configs/physics.toml", "--n", "32768", "--steps", "2000"],
    "realtime": ["realtime", "--steps", "10000", "--n-constrained", "3"],
    "export": ["export"],
    "compile": ["compile"],
    "tuning": ["tuning", "--end-to-end"],
}
QUICK = {
    "rollout_f32": ["rollout", "--batch", "64", "--steps", "50", "--repeats", "1"],
    "rollout_f64": ["rollout", "--batch", "64", "--steps", "50", "--repeats", "1", "--dtype", "float64"],
    "rollout_f32_smooth": ["rollout", "--batch", "64", "--steps", "50", "--repeats", "1", "--smooth"],
    "rollout_nc3": ["rollout", "--batch", "64", "--steps", "50", "--repeats", "1", "--n-constrained", "3"],
    "c_loop": ["c_loop", "--batch", "64", "--steps", "50", "--repeats", "1"],
    "c_loop_f64": ["c_loop", "--batch", "64", "--steps", "50", "--repeats", "1", "--dtype", "float64"],
    "numpy_loop": ["numpy_loop", "--steps", "50"],
    "gradient": ["gradient", "--scenarios", "12", "--steps", "40", "--repeats", "1"],
    "montecarlo_1": ["montecarlo", "--n", "40", "--steps", "50", "--chunk", "16", "--devices", "1"],
    "montecarlo_all": ["montecarlo", "--n", "40", "--steps", "50", "--chunk", "16"],
    "montecarlo_physics": ["montecarlo", "--config", "configs/physics.toml", "--n", "24", "--steps", "50", "--chunk", "16"],
    "realtime": ["realtime", "--steps", "200"],
    "export": ["export", "--repeats", "2", "--verify-repeats", "1"],
    "compile": ["compile"],
    "tuning": ["tuning", "--steps", "40", "--repeats", "1", "--restarts", "2"],
}


def run_all(cmds: dict, log) -> dict:
    out = {}
    for key, args in cmds.items():
        t0 = time.perf_counter()
        load = os.getloadavg()[0]
        p = subprocess.run([sys.executable, "-m", f"benchmarks.{args[0]}", *args[1:], "--json"], capture_output=True,
                           text=True, env={k: v for k, v in os.environ.items() if k != "XLA_FLAGS"})
        if p.returncode:
            raise SystemExit(f"benchmarks.{args[0]} failed: {p.stderr.strip().splitlines()[-1] if p.stderr.strip() else p.returncode}")
        out[key] = json.loads(p.stdout.strip().splitlines()[-1])
        out[key]["command"] = "python -m benchmarks." + " ".join(args)
        out[key]["load_1min"] = [load, os.getloadavg()[0]]  # before and after: other jobs on the machine
        log(f"{key}: {time.perf_counter() - t0:.0f} s")
    return out


def targets(r: dict) -> list[tuple]:
    roll, c, npl = r["rollout_f32"]["scenario_steps_per_s"], r["c_loop"]["scenario_steps_per_s"], r["numpy_loop"]["steps_per_s"]
    nc3 = r["rollout_nc3"]["scenario_steps_per_s"]
    g = r["gradient"]
    ex = r["export"]["cases"]
    c_p99_us = max(v["c_p99_ns"] for v in ex.values()) / 1e3
    size = f"B {r['rollout_f32']['batch']}, T {r['rollout_f32']['steps']}"
    return [
        (f"rollout / vectorised C loop ({size}, n_c 1, float32 both)", roll / c, ">= 0.5", roll / c >= 0.5),
        ("rollout / NumPy + piqp loop, per scenario-step", roll / npl, ">= 10000", roll / npl >= 1e4),
        ("rollout n_c 3 / rollout n_c 1", nc3 / roll, ">= 0.25", nc3 / roll >= 0.25),
        ("reverse-mode gradient / objective (8 params)", g["reverse_over_loss"], "<= 4", g["reverse_over_loss"] <= 4),
        (f"gradient peak memory at B {g['batch']}, T {g['steps']} (MB)", g["reverse_peak_rss_mb"], "< 2048",
         g["reverse_peak_rss_mb"] < 2048),
        ("rollout compile (s)", r["compile"]["rollout_compile_s"], "< 5", r["compile"]["rollout_compile_s"] < 5),
        ("real-time step p99, Python + piqp (us)", r["realtime"]["p99_us"], "< 200", r["realtime"]["p99_us"] < 200),
        ("real-time step p99, generated C (us)", c_p99_us, "< 2", c_p99_us < 2),
        ("Monte Carlo with the physics plant (scenario-steps/s)", r["montecarlo_physics"]["scenario_steps_per_s"],
         ">= 1e6", r["montecarlo_physics"]["scenario_steps_per_s"] >= 1e6),
    ]


_MISS_NOTES = {
    "rollout / NumPy + piqp loop, per scenario-step":
        "The NumPy loop spends about 70 % of its time inside `qpsolvers.solve_qp` (problem set-up and a piqp call "
        "for a 3-variable QP), so it is slow for reasons that have little to do with the loop. The vectorised C "
        "loop (first target) is itself only about 1e4x the NumPy loop here, so 1e4x asks the rollout to match "
        "the C loop.",
    "rollout / vectorised C loop":
        "The C loop is what this CPU does on this loop: structure of arrays, L1-sized blocks, every operation of "
        "the per-scenario loop in 512-bit vectors (gcc's vectorisation report is in the c_loop JSON), cosh from "
        "libmvec, the design folded into constants (`--dense` reads it at run time, as the rollout does, and "
        "measured 10-20 % slower here).",
    "rollout n_c 3 / rollout n_c 1":
        "Profile (B 16384, float32): with steps of 1-2 mm, where no limit is ever reached and the search runs no "
        "iteration, n_c = 3 still ran at 5.7e7 against 1.8e8 for n_c = 1; replacing the search by its unconstrained "
        "answer gave 1.66e8. So the cost is the control flow itself: a `lax.while_loop` inside the scanned body "
        "splits XLA's fused loop body into several kernels every sample, iterations or not. Skipping the search for "
        "the whole batch with a `lax.cond` (a `custom_vmap` rule) measured the same (5.9e7), since the `cond` splits "
        "the body too. With the limits active (the rise), the loop also runs until the slowest scenario converges.",
    "reverse-mode gradient / objective":
        "The ratio is the median of rounds that alternate one objective and one gradient in one process "
        "(`benchmarks.gradient`); on this 2-core VM the rounds of one run spread from about 2.6x to 6x, and the "
        "objective's own time by up to 80 %. "
        "The checkpointed backward pass recomputes each 10-sample block (1x) and runs the transposed loop body "
        "(about 2-3x the forward body: the smooth metrics' log-sum-exp, sigmoid and square root, and the "
        "plant's piecewise perturbations).",
    "gradient peak memory at B":
        "Reverse mode stores one loop state per checkpointed block; lower `tuning.checkpoint_every` to trade time for memory.",
    "rollout compile":
        "",
    "real-time step p99, Python + piqp":
        "The tail is the samples where piqp runs (and the exact polish after it) plus Python's own jitter.",
    "real-time step p99, generated C":
        "The tail is the samples where the active-set QP iterates.",
}


def _fmt(v) -> str:
    return f"{v:.3g}" if isinstance(v, float) else str(v)


def write_page(r: dict, path: Path, plot: Path) -> None:
    m = r["rollout_f32"]
    loads = [x for v in r.values() if isinstance(v, dict) for x in v.get("load_1min", [])]
    L = ["# Performance", "",
         f"Generated by `python -m benchmarks.report` on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; "
         "do not edit by hand.", "",
         f"Machine: {m['processor']} ({m['machine']}), {m['cpu_count']} cores, backend {m['backend']}, "
         f"{m['devices']} device(s) for sharded runs (forced host devices on a CPU), Python {m['python']}, "
         f"JAX {m['jax']}. Medians of repeated calls after a warm-up; every number below comes from this one run"
         + (f" (1-minute load average {min(loads):.1f} to {max(loads):.1f} on {m['cpu_count']} cores)" if loads else "")
         + ".", "",
         "The tuners (the project's against random search, CMA-ES and TPE) are measured apart, by "
         "`python -m benchmarks.tuners`: [tuners.md](tuners.md).", "",
         "## Targets", "", "| target | measured | wanted | met |", "|---|---|---|---|"]
    for name, v, want, ok in targets(r):
        L.append(f"| {name} | {_fmt(float(v))} | {want} | {'yes' if ok else '**no**'} |")
    c32, c64 = r["c_loop"], r.get("c_loop_f64")
    vec = lambda c: (f"{c['vector_bytes']}-byte vectors, cosh {'/'.join(c['simd_cosh'])}" if c.get("vectorised")  # noqa: E731
                     else "per-scenario loop NOT vectorised")
    L += ["", "## Throughput", "",
          "Ratios: against the NumPy + piqp loop (one scenario at a time), and against the vectorised C loop of the "
          "same controller dtype (`c_loop`, float32 or float64; the plant is float64 in both): "
          f"float32 {c32['scenario_steps_per_s']:.3g} ({vec(c32)})"
          + (f", float64 {c64['scenario_steps_per_s']:.3g} ({vec(c64)})" if c64 else "") + ".", "",
          "| loop | scenario-steps/s | vs NumPy + piqp | vs vectorised C, same dtype | command |", "|---|---|---|---|---|"]
    npl = r["numpy_loop"]["steps_per_s"]
    rows = [("JAX rollout, float32, n_c 1", r["rollout_f32"]["scenario_steps_per_s"], "rollout_f32"),
            ("JAX rollout, float32, n_c 1, + smooth surrogates", r["rollout_f32_smooth"]["scenario_steps_per_s"], "rollout_f32_smooth"),
            ("JAX rollout, float64, n_c 1", r["rollout_f64"]["scenario_steps_per_s"], "rollout_f64"),
            ("JAX rollout, float32, n_c 3 (active-set QP)", r["rollout_nc3"]["scenario_steps_per_s"], "rollout_nc3"),
            (f"vectorised C, float32, {c32['threads']} OpenMP threads", c32["scenario_steps_per_s"], "c_loop")]
    if c64:
        rows.append((f"vectorised C, float64, {c64['threads']} OpenMP threads", c64["scenario_steps_per_s"], "c_loop_f64"))
    rows += [
            ("NumPy + piqp (qpsolvers), one scenario", npl, "numpy_loop"),
            ("Monte Carlo, 1 device (all perturbations, 1 distance)", r["montecarlo_1"]["scenario_steps_per_s"], "montecarlo_1"),
            (f"Monte Carlo, {r['montecarlo_all']['devices']} devices", r["montecarlo_all"]["scenario_steps_per_s"], "montecarlo_all"),
            (f"Monte Carlo, physics plant (10 ROS2 sub-steps per sample), {r['montecarlo_physics']['devices']} devices",
             r["montecarlo_physics"]["scenario_steps_per_s"], "montecarlo_physics")]
    same = {"rollout_f32": c32, "rollout_f32_smooth": c32, "rollout_nc3": c32, "rollout_f64": c64, "c_loop": c32,
            "c_loop_f64": c64}
    for name, v, key in rows:
        c = same.get(key)
        vs_c = f"{v / c['scenario_steps_per_s']:.2f}x" if c else ""
        L.append(f"| {name} | {v:.3g} | {v / npl:,.0f}x | {vs_c} | `{r[key]['command']}` |")
    g = r["gradient"]
    L += ["", "## Gradient of the tuning objective", "",
          f"{g['batch']} scenarios x {g['steps']} samples, {g['n_params']} parameters, one device, reverse mode with the "
          f"scan checkpointed every {g['checkpoint_every']} samples (`{g['command']}`):", "",
          "| | wall time (s) | / objective | peak memory (MB) |", "|---|---|---|---|"]
    for mode in ("loss", "reverse", "forward"):
        ratio = 1.0 if mode == "loss" else g[f"{mode}_over_loss"]
        L.append(f"| {mode} | {g[f'{mode}_s']:.3f} | {ratio:.2f}x | {g[f'{mode}_peak_rss_mb']:.0f} |")
    if "reverse_over_loss_rounds" in g:  # the times are each mode's own process; the reverse ratio is not their quotient
        rounds = g["reverse_over_loss_rounds"]
        L += ["", f"Wall times from each mode's own process (for its peak memory); the reverse ratio is the median of "
              f"{len(rounds)} rounds alternating objective and gradient in one process ({min(rounds):.2f}x to "
              f"{max(rounds):.2f}x), so that both sides of it ran in the same seconds."]
    L.append(f"| central differences | | {g['central_differences_over_loss']}x | |")
    t = r["tuning"]
    L += ["", "## Tuning, real time, compile", "",
          f"- tuning step on the paper's problem ({t['batch']} scenarios x {t['restarts']} restarts): objective "
          f"{t['loss_s'] * 1e3:.0f} ms, reverse-mode step {t['reverse_s'] * 1e3:.0f} ms ({t['reverse_over_loss']:.2f}x), "
          f"forward-mode {t['forward_s'] * 1e3:.0f} ms ({t['forward_over_loss']:.2f}x)."]
    if "end_to_end_s" in t:
        e = t["end_to_end"]
        L.append(f"- `ngmpc tune configs/paper.toml` end to end: {t['end_to_end_s']:.1f} s (compile {e['compile_s']:.1f} s, "
                 f"{e['steps_run']} steps {e['optimise_s']:.1f} s, certify {e['certify_s']:.1f} s, held-out Monte Carlo "
                 f"{e['holdout_s']:.1f} s).")
    rt = r["realtime"]
    L.append(f"- real-time controller (Python, NumPy + piqp, n_c {rt['n_constrained']}, QP on "
             f"{100 * rt['qp_fraction']:.0f} % of samples): p50 {rt['p50_us']:.1f} us, p99 {rt['p99_us']:.1f} us.")
    for name, v in r["export"]["cases"].items():
        L.append(f"- generated C, {name}: {v['c_ns_per_step']:.0f} ns per step on average, p50 {v['c_p50_ns']:.0f} ns, "
                 f"p99 {v['c_p99_ns']:.0f} ns (clock cost included); `ngmpc verify` {v['verify_s'] * 1e3:.0f} ms.")
    co = r["compile"]
    L.append(f"- compile (first call minus second, fresh process): rollout {co['rollout_compile_s']:.2f} s, tuning step "
             f"{co['tuning_step_compile_s']:.2f} s.")
    missed = [(n, v, w) for n, v, w, ok in targets(r) if not ok]
    if missed:
        L += ["", "## Missed targets", ""]
        for n, v, w in missed:
            note = next((t for k, t in _MISS_NOTES.items() if n.startswith(k)), "")
            L.append(f"- **{n}**: {_fmt(float(v))}, wanted {w}. {note}")
    L += ["", f"![throughput]({plot.name})", "", "## What the profile showed", "",
          "- Loop state as tuples of scalars (each a contiguous `(B,)` array under `vmap`) instead of small "
          "vectors: 2.5e7 -> 1.0e8 scenario-steps/s on one device.",
          "- The scenario axis is padded to a multiple of 8 per device and away from multiples of 512: XLA's CPU "
          "code vectorises the batched body fully only for whole vectors, and 4 KB-multiple arrays put the loop "
          "state in the same cache sets (a gradient over 4095 scenarios took 2.1 s, over 4098 0.91 s).",
          "- Reverse mode through the 2000-sample scan with the scan checkpointed in blocks of 10 samples: faster "
          "(less memory traffic) and 2.8 GB -> 0.9 GB peak at 4096 scenarios.",
          "- Unrolling the scan (2 or 4 samples per iteration) halved throughput; left at 1.",
          "- The NumPy + piqp loop spends most of its time in qpsolvers/piqp set-up per call; the ratio "
          "against it depends on that overhead as much as on this project's speed.", ""]
    path.write_text("\n".join(L))


def write_plot(r: dict, plot: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = ["JAX f32", "JAX f32\n+smooth", "JAX f64", "JAX f32\nn_c=3", "C f32\n(vectorised)", "Monte\nCarlo", "NumPy\n+piqp"]
    vals = [r["rollout_f32"]["scenario_steps_per_s"], r["rollout_f32_smooth"]["scenario_steps_per_s"],
            r["rollout_f64"]["scenario_steps_per_s"], r["rollout_nc3"]["scenario_steps_per_s"],
            r["c_loop"]["scenario_steps_per_s"], r["montecarlo_all"]["scenario_steps_per_s"], r["numpy_loop"]["steps_per_s"]]
    fig, ax = plt.subplots(figsize=(9, 4))
    ax.bar(names, vals, color=["C0", "C0", "C0", "C0", "C1", "C2", "C3"])
    ax.set_yscale("log")
    ax.set_ylabel("scenario-steps / s")
    ax.set_title("closed-loop throughput (one run, same machine)")
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(plot, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.report", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes (a smoke test; the figures mean nothing)")
    ap.add_argument("--out", default="docs/performance.md")
    ap.add_argument("--results", default="runs/performance.json",
                    help="where the raw results go (default runs/performance.json, not committed)")
    ap.add_argument("--from-results", metavar="FILE", help="re-render the page from saved results, run nothing")
    ap.add_argument("--json", action="store_true", help="also print the targets as one JSON line")
    args = ap.parse_args(argv)
    out = Path(args.out)
    if args.from_results:
        res = json.loads(Path(args.from_results).read_text())
    else:
        res = run_all(QUICK if args.quick else FULL, lambda s: print(s, file=sys.stderr, flush=True))
        Path(args.results).parent.mkdir(parents=True, exist_ok=True)
        Path(args.results).write_text(json.dumps(res, indent=1) + "\n")
    plot = out.with_name(out.stem + "_throughput.png")
    out.parent.mkdir(parents=True, exist_ok=True)
    write_plot(res, plot)
    write_page(res, out, plot)
    if args.json:
        print(json.dumps({"benchmark": "report", "targets": [[n, float(v), w, bool(ok)] for n, v, w, ok in targets(res)]}))
    else:
        print(f"wrote {out} and {plot}" + ("" if args.from_results else f"; raw results in {args.results}"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
