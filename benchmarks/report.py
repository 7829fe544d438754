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
    "rollout_f32_small": ["rollout", "--batch", "1024", "--steps", "2000", "--dtype", "float32", "--repeats", "9"],
    "rollout_nc3": ["rollout", "--batch", "16384", "--steps", "2000", "--dtype", "float32", "--n-constrained", "3"],
    "c_loop": ["c_loop", "--batch", "16384", "--steps", "2000", "--dtype", "float32"],
    "c_loop_f64": ["c_loop", "--batch", "16384", "--steps", "2000", "--dtype", "float64"],
    "numpy_loop": ["numpy_loop", "--steps", "2000"],
    "gradient": ["gradient", "--scenarios", "4096", "--steps", "2000"],
    "montecarlo_1": ["montecarlo", "--n", "200000", "--steps", "2000", "--devices", "1"],
    "montecarlo_1_core": ["montecarlo", "--n", "200000", "--steps", "2000", "--devices", "1", "--cores", "1"],
    "montecarlo_all": ["montecarlo", "--n", "200000", "--steps", "2000"],
    "montecarlo_physics": ["montecarlo", "--config", "configs/physics.toml", "--n", "32768", "--steps", "2000"],
    "realtime": ["realtime", "--steps", "10000", "--n-constrained", "3"],
    "export": ["export"],
    "compile": ["compile"],
    "tuning": ["tuning", "--end-to-end"],
    "profile": ["loop_profile"],
    "profile_f64": ["loop_profile", "--dtype", "float64"],
    "profile_nc3": ["loop_profile", "--n-constrained", "3"],
    "profile_gradient": ["loop_profile", "--gradient", "--scenarios", "4096", "--steps", "2000"],
}
QUICK = {
    "rollout_f32": ["rollout", "--batch", "64", "--steps", "50", "--repeats", "1"],
    "rollout_f64": ["rollout", "--batch", "64", "--steps", "50", "--repeats", "1", "--dtype", "float64"],
    "rollout_f32_smooth": ["rollout", "--batch", "64", "--steps", "50", "--repeats", "1", "--smooth"],
    "rollout_f32_small": ["rollout", "--batch", "16", "--steps", "50", "--repeats", "1"],
    "rollout_nc3": ["rollout", "--batch", "64", "--steps", "50", "--repeats", "1", "--n-constrained", "3"],
    "c_loop": ["c_loop", "--batch", "64", "--steps", "50", "--repeats", "1"],
    "c_loop_f64": ["c_loop", "--batch", "64", "--steps", "50", "--repeats", "1", "--dtype", "float64"],
    "numpy_loop": ["numpy_loop", "--steps", "50"],
    "gradient": ["gradient", "--scenarios", "12", "--steps", "40", "--repeats", "1"],
    "montecarlo_1": ["montecarlo", "--n", "40", "--steps", "50", "--chunk", "16", "--devices", "1"],
    "montecarlo_1_core": ["montecarlo", "--n", "40", "--steps", "50", "--chunk", "16", "--devices", "1", "--cores", "1"],
    "montecarlo_all": ["montecarlo", "--n", "40", "--steps", "50", "--chunk", "16"],
    "montecarlo_physics": ["montecarlo", "--config", "configs/physics.toml", "--n", "24", "--steps", "50", "--chunk", "16"],
    "realtime": ["realtime", "--steps", "200"],
    "export": ["export", "--repeats", "2", "--verify-repeats", "1"],
    "compile": ["compile"],
    "tuning": ["tuning", "--steps", "40", "--repeats", "1", "--restarts", "2"],
    "profile": ["loop_profile", "--batch", "16", "--steps", "10"],
    "profile_f64": ["loop_profile", "--batch", "16", "--steps", "10", "--dtype", "float64"],
    "profile_nc3": ["loop_profile", "--batch", "16", "--steps", "10", "--n-constrained", "3"],
    "profile_gradient": ["loop_profile", "--gradient", "--scenarios", "12", "--steps", "40"],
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


def _c_against(key: str, c: dict, dtype: str) -> str:
    """What a ratio against the C loop is against: the run, its dtype, whether gcc vectorised it, its threads."""
    vec = "vectorised" if c.get("vectorised") else "NOT vectorised"
    return f"`{key}`: the same loop in C, {dtype}, {vec} (gcc's report), {c.get('threads', '?')} threads"


def targets(r: dict) -> list[tuple]:
    """``(name, measured, wanted, met, yardstick)`` of every target, from one run's results."""
    roll, c, npl = r["rollout_f32"]["scenario_steps_per_s"], r["c_loop"]["scenario_steps_per_s"], r["numpy_loop"]["steps_per_s"]
    roll64, c64 = r["rollout_f64"]["scenario_steps_per_s"], r["c_loop_f64"]["scenario_steps_per_s"]
    nc3 = r["rollout_nc3"]["scenario_steps_per_s"]
    g = r["gradient"]
    ex = r["export"]["cases"]
    c_p99_us = max(v["c_p99_ns"] for v in ex.values()) / 1e3
    size = f"B {r['rollout_f32']['batch']}, T {r['rollout_f32']['steps']}"
    m1, mall = r["montecarlo_1"], r["montecarlo_all"]
    nd = mall["devices"]
    mc = mall["scenario_steps_per_s"] / m1["scenario_steps_per_s"]
    out = [
        (f"rollout / vectorised C loop ({size}, n_c 1, float32 both)", roll / c, ">= 0.5", roll / c >= 0.5,
         _c_against("c_loop", r["c_loop"], "float32")),
        (f"rollout / vectorised C loop ({size}, n_c 1, float64 both)", roll64 / c64, ">= 0.5", roll64 / c64 >= 0.5,
         _c_against("c_loop_f64", r["c_loop_f64"], "float64")),
        ("rollout / NumPy + piqp loop, per scenario-step", roll / npl, ">= 10000", roll / npl >= 1e4,
         "`numpy_loop`: one scenario at a time, the QP by qpsolvers + piqp"),
        ("rollout n_c 3 / rollout n_c 1", nc3 / roll, ">= 0.25", nc3 / roll >= 0.25,
         "the same rollout with the clip (n_c 1)"),
        ("reverse-mode gradient / objective (8 params)", g["reverse_over_loss"], "<= 4", g["reverse_over_loss"] <= 4,
         "one objective evaluation, alternated with the gradient in one process"),
        (f"gradient peak memory at B {g['batch']}, T {g['steps']} (MB)", g["reverse_peak_rss_mb"], "< 2048",
         g["reverse_peak_rss_mb"] < 2048, "peak resident memory of the gradient's own process"),
        (f"Monte Carlo, {nd} devices / 1 device, compile included", mc, ">= 1.8", mc >= 1.8,
         "`montecarlo_1`: the same run on one device"),
    ]
    if "warm_scenario_steps_per_s" in m1 and "warm_scenario_steps_per_s" in mall:
        w = mall["warm_scenario_steps_per_s"] / m1["warm_scenario_steps_per_s"]
        out.append((f"Monte Carlo, {nd} devices / 1 device, warm", w, ">= 1.8", w >= 1.8,
                    "the same run's second call on one device"))
    out += [
        ("rollout compile (s)", r["compile"]["rollout_compile_s"], "< 5", r["compile"]["rollout_compile_s"] < 5,
         "first call minus second, fresh process"),
        ("real-time step p99, Python + piqp (us)", r["realtime"]["p99_us"], "< 200", r["realtime"]["p99_us"] < 200,
         "wall clock per step"),
        ("real-time step p99, generated C (us)", c_p99_us, "< 2", c_p99_us < 2, "wall clock per step"),
        ("Monte Carlo with the physics plant (scenario-steps/s)", r["montecarlo_physics"]["scenario_steps_per_s"],
         ">= 1e6", r["montecarlo_physics"]["scenario_steps_per_s"] >= 1e6, "absolute"),
    ]
    return out


def _small_batch(r: dict, p: dict) -> str:
    """The float32 rollout's time per sample on a small and a large batch: a fixed cost per
    sample (the kernels' launches) and a cost per scenario, set against the C loop's."""
    sm, big, c = r.get("rollout_f32_small"), r["rollout_f32"], r["c_loop"]
    if not sm:
        return ""
    pts = []
    for x in (sm, big):
        nd = max(x.get("devices", 1), 1)
        per_dev = x["batch"] // nd
        pts.append((per_dev, per_dev / (x["scenario_steps_per_s"] / nd)))   # (scenarios, seconds per sample)
    (b1, t1), (b2, t2) = pts
    out = (f"With {b1} scenarios per device ({b1 * p['bytes_per_scenario_step'] / 1024:,.0f} KB per sample; "
           f"`{sm['command']}`) it ran at {sm['scenario_steps_per_s']:.3g} scenario-steps/s, "
           f"{sm['scenario_steps_per_s'] / big['scenario_steps_per_s']:.2f}x the large batch's rate: ")
    if b2 == b1 or t2 <= t1:
        return out + "the two batches do not separate a fixed cost from a cost per scenario. "
    per_scen = (t2 - t1) / (b2 - b1)
    fixed = t1 - per_scen * b1
    c_per = c.get("threads", 1) / c["scenario_steps_per_s"]
    if fixed <= 0:
        return (out + f"no fixed cost per sample shows; a scenario costs {t1 / b1 * 1e9:.1f} ns a sample on the small "
                f"batch and {t2 / b2 * 1e9:.1f} ns on the large, against the C loop's {c_per * 1e9:.1f} ns on one thread. ")
    return (out + f"a sample costs {fixed * 1e6:.1f} us on a device whatever its batch "
            f"({fixed * 1e6 / max(p['kernels_per_sample'], 1):.2f} us a kernel; "
            f"{100 * fixed / t2:.0f} % of the large batch's sample) and {per_scen * 1e9:.1f} ns per scenario, "
            f"**{per_scen / c_per:.1f}x** the C loop's {c_per * 1e9:.1f} ns per scenario on one thread. ")


def _why(r: dict, name: str) -> str:
    """What the run's own profile says about a missed target (numbers from ``r``), or ''."""
    pr, pr64, pg, pn = r.get("profile"), r.get("profile_f64"), r.get("profile_gradient"), r.get("profile_nc3")
    cpu = r["rollout_f32"].get("backend", "cpu") == "cpu"
    if name.startswith("rollout / vectorised C loop") and cpu:
        f64 = "float64" in name
        p, c, roll = (pr64, r["c_loop_f64"], r["rollout_f64"]) if f64 else (pr, r["c_loop"], r["rollout_f32"])
        if not p:
            return ""
        rate = roll["scenario_steps_per_s"]
        cb = c.get("state_bytes_per_scenario_step")
        per_dev = roll["batch"] // max(roll.get("devices", 1), 1)
        l2 = roll.get("l2_kb")
        moved_kb = per_dev * p["bytes_per_scenario_step"] / 1024
        return (f"Per sample the rollout's scanned body runs {p['kernels_per_sample']} kernels with "
                f"{p['ops_per_scenario_step']} elementwise instructions per scenario between them, and the kernels read "
                f"and write {p['bytes_per_scenario_step']} bytes per scenario in memory (`{p['command']}`; the counts do "
                f"not depend on the batch): {p['bytes_per_scenario_step'] * rate / 1e9:.0f} GB/s in all at the measured "
                f"rate, {moved_kb:,.0f} KB per sample on each device's {per_dev} scenarios"
                + (f", against {l2} KB of L2 cache on core 0. " if l2 else ". ")
                + (_small_batch(r, p) if not f64 else "")
                + (f"The C loop reads and writes {cb} bytes per scenario-step, in blocks of {c.get('block')} scenarios "
                   f"({c.get('block', 0) * cb // 2048} KB of loop state"
                   + (f", against a {c['l1d_kb']} KB L1 data cache" if c.get("l1d_kb") else "")
                   + "), one loop over the scenarios in which each operation's result goes straight to the next. "
                   if cb else "")
                + "XLA's CPU backend does not fuse the scanned body into one loop over the scenarios: a value used "
                "by several kernels is either recomputed in each or passed through memory "
                "(`ngmpc_jax._soa.computed_once` chooses memory for the law)"
                + (f", so the rollout moves {p['bytes_per_scenario_step'] / cb:.1f}x the C loop's bytes." if cb else "."))
    if name.startswith("reverse-mode gradient") and pg:
        o, gr = pg["objective"], pg["gradient"]
        timed = r["gradient"]["reverse_over_loss"]
        lo_, hi_ = sorted((pg["ops_ratio"], pg["kernels_ratio"]))
        where = ("between the two" if lo_ <= timed <= hi_ else "below both" if timed < lo_ else "above both")
        ck = pg["checkpoint_every"]
        return (f"The gradient's loops (`{pg['command']}`) run {gr['ops_per_scenario_step']:.0f} elementwise instructions "
                f"per scenario-step against the objective's {o['ops_per_scenario_step']:.0f}, **{pg['ops_ratio']:.2f}x**, in "
                f"{gr['kernels_per_sample']:.0f} kernels against {o['kernels_per_sample']:.0f}, **{pg['kernels_ratio']:.2f}x**, "
                f"moving {pg['bytes_ratio']:.2f}x the bytes"
                + (f" (the forward scan that stores a carry every {ck} samples, each block recomputed with its residuals "
                   "stored, one kernel each, and the transposed block)" if ck else "")
                + f". The timed ratio, {timed:.2f}x, is {where}."
                + (" Without checkpointing one forward pass goes, but on 2026-12-24 peak memory passed 2 GB at 4096 "
                   "scenarios x 2000 samples (2.8 GB), and blocks of 20 and 40 samples measured no better "
                   "(performance-history.md)." if ck else ""))
    if name.startswith("Monte Carlo,") and "devices / 1 device" in name:
        one, core, alln = r["montecarlo_1"], r.get("montecarlo_1_core"), r["montecarlo_all"]
        nd = alln["devices"]
        key = "warm_scenario_steps_per_s" if "warm" in name else "scenario_steps_per_s"
        if (not cpu or nd < 2 or not core or core.get("cores") != 1 or key not in core or key not in one
                or one.get("cores", 0) < 2):
            return ""
        ceiling = nd * core[key] / one[key]
        return (f"One device ran {one[key]:.3g} scenario-steps/s on all {one['cores']} cores and {core[key]:.3g} pinned to "
                f"one (`{core['command']}`): it already takes {one[key] / core[key]:.2f}x a core's rate from the others "
                "(XLA's CPU runtime runs a program's independent kernels, the plant's, the observer's and the metrics', "
                f"on the process's thread pool). {nd} devices, at best {nd} x the one-core rate, can reach "
                f"**{ceiling:.2f}x** one device on this machine; where each device has cores of its own (several GPUs, "
                "several hosts) that ceiling does not apply.")
    if name.startswith("rollout / NumPy"):
        f = r["numpy_loop"].get("qp_fraction")
        return (f"The NumPy loop spends {100 * f:.0f} % of its time in `qpsolvers.solve_qp` (problem set-up and a piqp "
                "call for a 3-variable QP)." if f is not None else "")
    if name.startswith("rollout n_c 3") and pn and pr:
        loops = "; ".join(f"{x['kernels_per_sample']} kernels and {x['ops_per_scenario_step']} instructions a pass at "
                          f"depth {x['depth']}" for x in pn.get("inner_loops", []))
        return (f"At every sample n_c 3 runs {pn['kernels_per_sample']} kernels and {pn['ops_per_scenario_step']} "
                f"instructions per scenario against n_c 1's {pr['kernels_per_sample']} and {pr['ops_per_scenario_step']} "
                f"(`{pn['command']}`: the enumeration of the QP's 27 active sets), plus, at the samples where some "
                f"scenario needs them, the loops inside ({loops}).")
    if name.startswith("gradient peak memory"):
        return "Reverse mode stores one loop state per checkpointed block; lower `tuning.checkpoint_every` to trade time for memory."
    if name.startswith("real-time step p99, Python"):
        rt = r["realtime"]
        return (f"p50 {rt['p50_us']:.0f} us; the tail is the {100 * rt['qp_fraction']:.1f} % of samples where piqp runs "
                "(and the exact polish after it), plus Python's own jitter.")
    if name.startswith("real-time step p99, generated C"):
        return "The tail is the samples where the active-set QP iterates (the per-case p50 and p99 are below)."
    return ""


def _fmt(v) -> str:
    return f"{v:.3g}" if isinstance(v, float) else str(v)


def write_page(r: dict, path: Path, plot: Path, measured: float | None = None) -> None:
    """The page; ``measured`` (seconds since the epoch, default now) is when the results were taken."""
    m = r["rollout_f32"]
    loads = [x for v in r.values() if isinstance(v, dict) for x in v.get("load_1min", [])]
    L = ["# Performance", "",
         f"Generated by `python -m benchmarks.report` from the run of "
         f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime(measured))}; "
         "do not edit by hand.", "",
         f"Machine: {m['processor']} ({m['machine']}), {m['cpu_count']} cores, backend {m['backend']}, "
         f"{m['devices']} device(s) for sharded runs (forced host devices on a CPU), Python {m['python']}, "
         f"JAX {m['jax']}. Medians of repeated calls after a warm-up; every number below comes from this one run"
         + (f" (1-minute load average {min(loads):.1f} to {max(loads):.1f} on {m['cpu_count']} cores)" if loads else "")
         + ".", "",
         "The tuners (the project's against random search, CMA-ES and TPE) are measured apart, by "
         "`python -m benchmarks.tuners`: [tuners.md](tuners.md).", "",
         "## Targets", "", "Each ratio is measured in this run, both sides on this machine; the last column says what it "
         "is measured against.", "",
         "| target | measured | wanted | met | against |", "|---|---|---|---|---|"]
    for name, v, want, ok, against in targets(r):
        L.append(f"| {name} | {_fmt(float(v))} | {want} | {'yes' if ok else '**no**'} | {against} |")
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
            *([(f"JAX rollout, float32, n_c 1, B {r['rollout_f32_small']['batch']}",
                r["rollout_f32_small"]["scenario_steps_per_s"], "rollout_f32_small")] if "rollout_f32_small" in r else []),
            ("JAX rollout, float32, n_c 1, + smooth surrogates", r["rollout_f32_smooth"]["scenario_steps_per_s"], "rollout_f32_smooth"),
            ("JAX rollout, float64, n_c 1", r["rollout_f64"]["scenario_steps_per_s"], "rollout_f64"),
            ("JAX rollout, float32, n_c 3 (active-set QP)", r["rollout_nc3"]["scenario_steps_per_s"], "rollout_nc3"),
            (f"vectorised C, float32, {c32['threads']} OpenMP threads", c32["scenario_steps_per_s"], "c_loop")]
    if c64:
        rows.append((f"vectorised C, float64, {c64['threads']} OpenMP threads", c64["scenario_steps_per_s"], "c_loop_f64"))
    rows += [
            ("NumPy + piqp (qpsolvers), one scenario", npl, "numpy_loop"),
            ("Monte Carlo, 1 device (all perturbations, 1 distance)", r["montecarlo_1"]["scenario_steps_per_s"], "montecarlo_1"),
            *([("Monte Carlo, 1 device pinned to 1 core", r["montecarlo_1_core"]["scenario_steps_per_s"], "montecarlo_1_core")]
              if "montecarlo_1_core" in r else []),
            (f"Monte Carlo, {r['montecarlo_all']['devices']} devices", r["montecarlo_all"]["scenario_steps_per_s"], "montecarlo_all"),
            (f"Monte Carlo, physics plant (10 ROS2 sub-steps per sample), {r['montecarlo_physics']['devices']} devices",
             r["montecarlo_physics"]["scenario_steps_per_s"], "montecarlo_physics")]
    same = {"rollout_f32": c32, "rollout_f32_small": c32, "rollout_f32_smooth": c32, "rollout_nc3": c32, "rollout_f64": c64, "c_loop": c32,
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
    missed = [(n, v, w) for n, v, w, ok, _ in targets(r) if not ok]
    if missed:
        L += ["", "## Missed targets, and what the profile says", ""]
        for n, v, w in missed:
            L.append(f"- **{n}**: {_fmt(float(v))}, wanted {w}. {_why(r, n)}".rstrip())
    L += ["", f"![throughput]({plot.name})", "",
          "How the rollout got here (the loop state as tuples of scalars, padding, the law computed once per sample, "
          "the QP's active sets enumerated, per-device programs) and every earlier measurement, with what was tried "
          "and did not help: [performance-history.md](performance-history.md).", ""]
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
    # re-rendered from saved results: the run's time is the results file's
    write_page(res, out, plot, Path(args.from_results).stat().st_mtime if args.from_results else None)
    if args.json:
        print(json.dumps({"benchmark": "report", "targets": [[n, float(v), w, bool(ok), a] for n, v, w, ok, a in targets(res)]}))
    else:
        print(f"wrote {out} and {plot}" + ("" if args.from_results else f"; raw results in {args.results}"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
