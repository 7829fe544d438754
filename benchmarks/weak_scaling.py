"""Weak scaling of ``ngmpc montecarlo --distributed``: N processes on this host, the same work per process.

    python -m benchmarks.weak_scaling --processes 1 2 3 --per-process 8192 65536 --steps 2000

For each N, N processes (one forced host device each, CPU collectives over gloo, coordinator on
127.0.0.1) run ``ngmpc montecarlo configs/paper.toml --n N*PER --distributed`` at one distance
(100 mm) for ``--steps`` samples, chunks of ``--per-process`` scenarios per process. Reported per N
(the median of ``--repeats`` launches): the launch's wall time (process start to the last exit:
Python and JAX start-up, connecting, compiling, the Jury test, the rollouts, the gather, writing),
process 0's ``summary.json`` ``timing.wall_s`` (``run_montecarlo`` alone: compile included), and the
throughput per process, scenario-steps / wall / N. With two sizes, the marginal throughput per
process, (large - small) scenario-steps / (large - small wall) / N, leaves out what does not grow
with the scenarios (start-up, connecting, compiling). Ideal weak scaling keeps it constant; on a
host with fewer cores than processes it cannot (the processes share the cores).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launch(n_proc: int, per: int, steps: int, config: str, timeout_s: float = 1200) -> dict:
    """One launch of ``n_proc`` processes; wall time and process 0's summary timing."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "SLURM_", "OMPI_", "PMI_"))}
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=1"
    n = per * n_proc
    sets = ["experiment.distances_mm=[100.0]", f"experiment.duration_s={steps * 0.01}",
            f"montecarlo.chunk_size={n}", "montecarlo.envelope_scenarios=0"]
    with tempfile.TemporaryDirectory(prefix="ngmpc-weak-") as tmp:
        out = Path(tmp) / "out"
        port = _port()
        cmd = [sys.executable, "-m", "ngmpc_cli", "montecarlo", config, "--n", str(n), "--seed", "0",
               "--no-progress", "--out", str(out), *[a for s in sets for a in ("--set", s)],
               "--distributed", "--coordinator", f"127.0.0.1:{port}", "--num-processes", str(n_proc)]
        t0 = time.perf_counter()
        procs = [subprocess.Popen([*cmd, "--process-id", str(i)], cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.PIPE, text=True) for i in range(n_proc)]
        errs = [p.communicate(timeout=timeout_s)[1] for p in procs]
        wall = time.perf_counter() - t0
        if any(p.returncode for p in procs):
            raise SystemExit(f"weak_scaling: a launch of {n_proc} failed: {[e[-500:] for e in errs]}")
        summary = json.loads((out / "summary.json").read_text())
    return {"wall_s": wall, "montecarlo_wall_s": summary["timing"]["wall_s"], "scenario_steps": n * steps}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.weak_scaling", description=__doc__.splitlines()[0])
    ap.add_argument("--processes", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--per-process", type=int, nargs="+", default=[8192, 65536],
                    help="scenarios per process; with two sizes, also the marginal throughput between them")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--config", default="configs/paper.toml")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    rows = []
    for n_proc in args.processes:
        for per in args.per_process:
            runs = [launch(n_proc, per, args.steps, args.config) for _ in range(args.repeats)]
            wall = statistics.median(r["wall_s"] for r in runs)
            mc = statistics.median(r["montecarlo_wall_s"] for r in runs)
            steps = runs[0]["scenario_steps"]
            rows.append({"processes": n_proc, "per_process": per, "scenarios": per * n_proc, "steps": args.steps,
                         "wall_s": wall, "montecarlo_wall_s": mc, "walls_s": [r["wall_s"] for r in runs],
                         "per_process_scenario_steps_per_s": steps / wall / n_proc,
                         "per_process_scenario_steps_per_s_montecarlo": steps / mc / n_proc,
                         "load_avg_1min": os.getloadavg()[0]})
            if args.json:
                print(json.dumps(rows[-1]), flush=True)
    if not args.json:
        print("| processes | scenarios per process | launch wall (s) | run_montecarlo (s) | scenario-steps/s per "
              "process, launch | same, run_montecarlo | load average |")
        print("|---|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['processes']} | {r['per_process']} | {r['wall_s']:.1f} | {r['montecarlo_wall_s']:.1f} | "
                  f"{r['per_process_scenario_steps_per_s']:.3g} | {r['per_process_scenario_steps_per_s_montecarlo']:.3g}"
                  f" | {r['load_avg_1min']:.1f} |")
        if len(args.per_process) == 2:
            print()
            print("| processes | marginal scenario-steps/s per process (large - small run) | vs 1 process |")
            print("|---|---|---|")
            base = None
            for n_proc in args.processes:
                small, big = (r for r in rows if r["processes"] == n_proc)
                rate = (big["per_process"] - small["per_process"]) * args.steps / (big["wall_s"] - small["wall_s"])
                base = base or rate
                print(f"| {n_proc} | {rate:.3g} | {rate / base:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
