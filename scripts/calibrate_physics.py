"""Random search of the physics plant's uncertain parameters (docs/physics-plant.md).

    python scripts/calibrate_physics.py configs/physics.toml --n 60 --out runs/calibrate_physics

For each candidate: run the paper's identification on the physics plant (``ngmpc identify``),
design CMPC on the identified model (Table 1's horizons and weights), simulate it on the
physics plant at 50, 100 and 150 mm, and score it against the paper: the identification fit
(target >= 85 %), the dominant pole (0.9992) and CMPC's rise and settling times of Table 2.
Writes ``candidates.csv`` (every candidate, sorted by score) and ``best.toml`` (the config with
the best candidate's [physics_plant] and its identified [plant]).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# (name, low, high, log-scale?)
SPACE = (("conductance_dm3_s_bar", 0.04, 0.12, True), ("coulomb_N", 3.0, 25.0, True), ("static_ratio", 1.05, 1.6, False),
         ("valve_delay_ms", 0.2, 2.0, False), ("moving_mass_kg", 0.5, 3.0, True), ("viscous_N_s_m", 20.0, 400.0, True))


def evaluate(cfg, pc) -> dict:
    import jax.numpy as jnp

    from ngmpc_jax.closed_loop import rollout
    from ngmpc_jax.loop import LoopSpec
    from ngmpc_jax.config import ConfigError
    from ngmpc_jax import controllers
    from ngmpc_jax.identification import Excitation, identify
    from ngmpc_jax.model import Plant
    from ngmpc_jax.paper import paper_table2
    from ngmpc_jax.scenarios import simulated_plant

    pp = simulated_plant(dataclasses.replace(cfg, physics_plant=pc))
    try:
        idf = identify(pp, Excitation())
    except ConfigError:
        return {"score": np.inf}
    design = Plant(jnp.asarray(idf.Ap), jnp.asarray(idf.Bp.reshape(-1, 1)), jnp.asarray(idf.Cp.reshape(1, -1)))
    dist = np.asarray([50.0, 100.0, 150.0])
    res = rollout(LoopSpec.from_config(cfg, "cmpc", dtype="float64"), controllers.get("cmpc").params(cfg), dist,
                  pp, design)
    paper = paper_table2()
    tr = np.asarray(res.metrics.rise_time_s)
    ts = np.asarray(res.metrics.settling_time_s)
    pp2p = np.asarray(res.metrics.peak_to_peak_mm)
    err = []
    for i, d in enumerate(dist):
        p = paper[(float(d), "CMPC")]
        err += [abs(tr[i] - p["t_r_s"]) / p["t_r_s"], abs((ts[i] if np.isfinite(ts[i]) else 20.0) - p["t_s_s"]) / p["t_s_s"]]
    worst = float(np.nanmax(err)) if np.all(np.isfinite(tr)) else np.inf
    pole = max(abs(np.linalg.eigvals(idf.Ap)))
    score = worst + max(0.0, 85.0 - idf.fit_pct) / 20.0 + abs(pole - 0.9992) * 100
    return {"score": score, "fit_pct": idf.fit_pct, "dominant_pole": pole, "worst_rel_error": worst,
            "t_r": tr.tolist(), "t_s": ts.tolist(), "peak_to_peak_mm": pp2p.tolist(), "identified": idf}


def main(argv=None) -> int:
    import tomli_w

    from ngmpc_jax.config import config_to_dict, load_config

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("--n", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True)
    ap.add_argument("--refine", type=float, default=0.0, metavar="SPREAD",
                    help="sample around the config's [physics_plant] (log-normal, this relative spread) instead of SPACE")
    args = ap.parse_args(argv)
    cfg = load_config(args.config)
    rng = np.random.default_rng(args.seed)
    rows, best = [], None
    for i in range(args.n):
        draw = {}
        for name, lo, hi, log in SPACE:
            if args.refine:
                base = (cfg.physics_plant.static_N / cfg.physics_plant.coulomb_N if name == "static_ratio"
                        else getattr(cfg.physics_plant, name))
                draw[name] = float(np.clip(base * np.exp(args.refine * rng.standard_normal()), lo, hi))
            else:
                draw[name] = float(np.exp(rng.uniform(np.log(lo), np.log(hi))) if log else rng.uniform(lo, hi))
        kw = {k: v for k, v in draw.items() if k != "static_ratio"}
        kw["static_N"] = draw["coulomb_N"] * draw["static_ratio"]
        pc = dataclasses.replace(cfg.physics_plant, **kw) if i else cfg.physics_plant  # candidate 0: the defaults
        r = evaluate(cfg, pc)
        rows.append({**dataclasses.asdict(pc), **{k: v for k, v in r.items() if k != "identified"}})
        if best is None or r["score"] < best[0]["score"]:
            best = (r, pc)
        print(f"{i:3d} score {r['score']:.3f} fit {r.get('fit_pct', float('nan')):.1f} % "
              f"pole {r.get('dominant_pole', float('nan')):.5f} t_r {np.round(r.get('t_r', []), 2)} "
              f"t_s {np.round(r.get('t_s', []), 2)} p2p {np.round(r.get('peak_to_peak_mm', []), 1)}", flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows.sort(key=lambda r: r["score"])
    with open(out / "candidates.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]), extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    r, pc = best
    raw = config_to_dict(dataclasses.replace(cfg, physics_plant=pc))
    idf = r["identified"]
    raw["plant"].update(Ap=idf.Ap.tolist(), Bp=idf.Bp.tolist(), Cp=idf.Cp.tolist())
    (out / "best.toml").write_text(tomli_w.dumps(raw))
    print(f"best score {r['score']:.3f}: fit {r['fit_pct']:.1f} %, pole {r['dominant_pole']:.5f}, worst CMPC error "
          f"{100 * r['worst_rel_error']:.1f} %; wrote {out}/candidates.csv, best.toml")
    return 0


if __name__ == "__main__":
    sys.exit(main())
