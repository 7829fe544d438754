"""Batch tuning: ``ngmpc tune`` for every config in a folder, and a comparison table.

    python scripts/tune_batch.py CONFIG_DIR --out runs/tune_batch [--set SECTION.KEY=VALUE ...]

For each ``*.toml`` in CONFIG_DIR (for instance one per payload or supply pressure),
tunes it as ``ngmpc tune`` does and writes that command's files under
``OUT/<config>/`` (tuned.toml, history.csv, report.md, summary.json and the plots),
then ``OUT/comparison.csv`` and ``OUT/comparison.md``: per config, the robust objective
and the held-out Monte Carlo settling percentiles and failure rate before and after
tuning, and whether the tuned gains are certified. ``--set`` overrides apply to every
config. A config that fails validation is reported with its one-line error and skipped;
the exit code is then 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

COLUMNS = ("config", "objective_start", "objective_tuned", "settling_p50_start_s", "settling_p50_tuned_s",
           "settling_p95_start_s", "settling_p95_tuned_s", "failure_rate_start", "failure_rate_tuned", "certified",
           "k", "e_max", "R", "alpha", "poles", "wall_s")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="tune_batch", description=__doc__.splitlines()[0])
    ap.add_argument("config_dir")
    ap.add_argument("--out", required=True)
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE")
    args = ap.parse_args(argv)

    from ngmpc_jax.hostdevices import use_host_devices

    use_host_devices()
    import ngmpc_jax as ng
    from ngmpc_jax.io import atomic_dir, write_comparison
    from ngmpc_jax.programs import free_programs_if_needed
    from tuning.report import summary_line, write_tune_outputs
    from tuning.tune import tune

    configs = sorted(Path(args.config_dir).glob("*.toml"))
    if not configs:
        print(f"tune_batch: error: no *.toml in {args.config_dir}", file=sys.stderr)
        return 2
    rows, rc = [], 0
    with atomic_dir(args.out) as tmp:
        for path in configs:
            free_programs_if_needed()   # many configs' programs would exhaust the process's mappings
            try:
                cfg = ng.load_config(path, args.overrides)
                out = tune(cfg, progress=False)
            except ng.ConfigError as exc:
                print(f"tune_batch: skipping {path}: {exc}", file=sys.stderr)
                rc = 2
                continue
            (tmp / path.stem).mkdir()
            write_tune_outputs(tmp / path.stem, out, cfg, ng.__version__)
            mb, ma = out.before["montecarlo"], out.after["montecarlo"]
            st = lambda m, q: m["metrics"]["settling_time_s"][q]  # noqa: E731
            p = out.tuned
            rows.append([path.stem, out.objective_start["loss"], out.objective_tuned["loss"], st(mb, "p50"),
                         st(ma, "p50"), st(mb, "p95"), st(ma, "p95"), mb["failure_rate"], ma["failure_rate"],
                         out.certification["certified"], float(p.k), float(p.e_max), float(p.R), float(p.alpha),
                         " ".join(f"{float(x):.4g}" for x in p.poles), out.timing["total_s"]])
            print(f"{path.stem}: {summary_line(out, str(Path(args.out) / path.stem))}", flush=True)
        write_comparison(tmp, COLUMNS, rows)
    print(f"wrote {args.out}/comparison.csv and comparison.md")
    return rc


if __name__ == "__main__":
    sys.exit(main())
