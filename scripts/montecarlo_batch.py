"""Batch robustness study: the Monte Carlo of every config in a folder, side by side.

    python scripts/montecarlo_batch.py CONFIG_DIR --n 2000 --seed 0 --out runs/batch

For each ``*.toml`` in CONFIG_DIR (for instance one per payload or supply pressure),
runs the robustness Monte Carlo of ``ngmpc montecarlo`` for NG-CMPC and CMPC, writes
``OUT/<config>/<controller>/summary.json`` and a comparison table
``OUT/comparison.csv`` and ``OUT/comparison.md``. A config that fails validation is
reported with its one-line error and skipped; the exit code is then 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

COLUMNS = ("config", "controller", "n_scenarios", "failure_rate", "settling_time_s_p50", "settling_time_s_p95",
           "overshoot_pct_p95", "steady_state_error_mm_p95")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="montecarlo_batch", description=__doc__.splitlines()[0])
    ap.add_argument("config_dir")
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True)
    ap.add_argument("--controllers", nargs="+", default=["ng-cmpc", "cmpc"], choices=["ng-cmpc", "cmpc"])
    args = ap.parse_args(argv)

    import ngmpc_jax as ng
    from ngmpc_jax.io import atomic_dir, write_comparison, write_json
    from ngmpc_jax.programs import free_programs_if_needed
    from tuning.montecarlo import run_montecarlo, summarise

    configs = sorted(Path(args.config_dir).glob("*.toml"))
    if not configs:
        print(f"montecarlo_batch: error: no *.toml in {args.config_dir}", file=sys.stderr)
        return 2
    rows, rc = [], 0
    with atomic_dir(args.out) as tmp:
        for path in configs:
            free_programs_if_needed()   # many configs' programs would exhaust the process's mappings
            try:
                cfg = ng.load_config(path)
            except ng.ConfigError as exc:
                print(f"montecarlo_batch: skipping {path}: {exc}", file=sys.stderr)
                rc = 2
                continue
            for ctrl in args.controllers:
                res = run_montecarlo(cfg, ng.controllers.get(ctrl).params(cfg), args.n, args.seed,
                                     progress=False)
                s = summarise(res, controller=ctrl, config=str(path), package_version=ng.__version__)
                (tmp / path.stem / ctrl).mkdir(parents=True, exist_ok=True)
                write_json(tmp / path.stem / ctrl / "summary.json", s)
                m = s["metrics"]
                rows.append([path.stem, ctrl, s["n_scenarios"], s["failure_rate"], m["settling_time_s"]["p50"],
                             m["settling_time_s"]["p95"], m["overshoot_pct"]["p95"],
                             m["steady_state_error_mm"]["p95"]])
                print(f"{path.stem:>20} {ctrl:>8}: failure rate {100 * s['failure_rate']:.2f} %, "
                      f"settling p95 {m['settling_time_s']['p95']} s", flush=True)
        write_comparison(tmp, COLUMNS, rows)
    print(f"wrote {args.out}/comparison.csv and comparison.md")
    return rc


if __name__ == "__main__":
    sys.exit(main())
