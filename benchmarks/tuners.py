"""The project's tuners against the black-box tuners a control engineer would script instead.

    python -m benchmarks.tuners configs/paper.toml --budget-s 120 --seeds 0 1 2 --json

Every method minimises the same objective on the same scenario batch
(``tuning.problem.make_problem(cfg).loss``: the robust objective of ``ngmpc tune``) over the
same tuned numbers, and only certified points count. Wall time runs from the method's start;
each evaluator (one candidate for the peers, a generation for the population) is compiled once
per process before any clock starts, and its compile time is reported apart (``compile_s``);
the hybrid's gradient step compiles inside its budget. Each method gets the budget alone,
one after the other.

* ``population`` and ``hybrid``: this project's (:mod:`tuning.population`; the hybrid spends
  half the budget on the population search, then refines with gradients);
* ``gradient``: this project's gradient tuner (optax, restarts), until the budget;
* ``random``: uniform draws inside ``[tuning]``'s bounds (log-uniform for log-scaled numbers,
  sorted poles), one at a time;
* ``cmaes``: CMA-ES of the ``cmaes`` package (its defaults), one candidate at a time;
* ``tpe``: optuna's TPE sampler over the same bounds, one trial at a time.

The peers call the objective jitted once for one candidate, as a user would script it. The
peers live in the ``[bench]`` extra (``pip install -e '.[bench]'``). Writes ``tuners.json``
(curves: best certified objective against time, per method and seed) and ``tuners.png``
under ``--out`` (default runs/bench/tuners), and prints one JSON line with the summary.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from ._common import emit, machine

METHODS = ("hybrid", "population", "gradient", "random", "cmaes", "tpe")


class Recorder:
    """Best certified objective against wall time since ``start``."""

    def __init__(self, budget_s: float):
        self.t0 = time.perf_counter()
        self.budget_s = budget_s
        self.best = math.inf
        self.curve = []       # (t, best)
        self.evals = 0

    def add(self, loss: float, ok: bool, n: int = 1) -> None:
        self.evals += n
        if ok and math.isfinite(loss) and loss < self.best:
            self.best = float(loss)
        self.curve.append((time.perf_counter() - self.t0, self.best))

    def left(self) -> float:
        return self.budget_s - (time.perf_counter() - self.t0)


COMPILE_S: dict = {}    # what each evaluator's compilation took (outside every budget)
_CACHE: dict = {}


def _single(prob):
    """One candidate at a time, jitted and compiled once per process (before any clock starts)."""
    if ("single", id(prob)) in _CACHE:
        return _CACHE["single", id(prob)]
    import jax

    f = jax.jit(prob.loss)
    data = prob.data()

    def evaluate(theta) -> tuple[float, bool]:
        loss, terms = f(theta, data)
        return float(loss), bool(prob.certified(terms))

    t = time.perf_counter()
    evaluate(prob.theta0())
    COMPILE_S["one candidate"] = time.perf_counter() - t
    _CACHE["single", id(prob)] = evaluate
    return evaluate


def _batched(prob, popsize: int):
    """The population's batched evaluator, compiled once per process for ``popsize`` candidates."""
    if ("batch", id(prob), popsize) in _CACHE:
        return _CACHE["batch", id(prob), popsize]
    from tuning.population import batched_loss, flatten, unflatten

    # A generation is sharded over every device (on this 2-core CPU, two host devices: both
    # cores), which is the population's premise; a peer's single-candidate call runs on the
    # default device, as a user's script would.
    run = batched_loss(prob.loss, prob.certified)
    th = prob.theta0()
    t = time.perf_counter()
    np.asarray(run(unflatten(np.tile(flatten(th), (popsize, 1)), th), prob.data())[0])
    COMPILE_S[f"{popsize} candidates"] = time.perf_counter() - t
    _CACHE["batch", id(prob), popsize] = run
    return run


def _parts(prob) -> list:
    """``(group name, TuningProblem)``: one unnamed part, or a gain schedule's groups."""
    return list(zip(prob.names, prob.parts)) if hasattr(prob, "parts") else [(None, prob)]


def _assemble(per: dict):
    return per[None] if None in per else per


def _random_point(prob, rng):
    """Physical parameters uniform inside the bounds (log-uniform where log-scaled), as theta
    (every group's own draw for a schedule)."""
    return _assemble({name: _random_part(part, rng) for name, part in _parts(prob)})


def _random_part(prob, rng):
    import jax.numpy as jnp

    from tuning.params import to_theta

    sp, base = prob.space, prob.base
    vals = {}
    for name in sp.tuned:
        lo, hi = getattr(sp, name)
        if name == "poles":
            n = np.size(base.poles)
            vals[name] = jnp.asarray(np.sort(rng.uniform(lo, hi, n)))
        elif name in ("k", "e_max", "R"):
            vals[name] = jnp.asarray(math.exp(rng.uniform(math.log(lo), math.log(hi))))
        else:
            vals[name] = jnp.asarray(rng.uniform(lo, hi))
    return to_theta(base._replace(**vals), sp)


def run_random(prob, rec: Recorder, seed: int) -> None:
    ev = _single(prob)
    rng = np.random.default_rng(seed)
    while rec.left() > 0:
        try:
            theta = _random_point(prob, rng)
        except ValueError:   # poles drawn closer than the tuner's minimum spacing
            continue
        rec.add(*ev(theta))


def _vector(prob):
    from tuning.population import flatten, unflatten

    like = prob.theta0()
    return flatten(like), (lambda x: unflatten(np.asarray(x), like))


def run_cmaes(prob, rec: Recorder, seed: int) -> None:
    import cmaes

    ev = _single(prob)
    x0, back = _vector(prob)
    opt = cmaes.CMA(mean=x0, sigma=1.0, seed=seed)
    while rec.left() > 0:
        sols = []
        for _ in range(opt.population_size):
            x = opt.ask()
            loss, ok = ev(back(x))
            rec.add(loss, ok)
            sols.append((x, loss if math.isfinite(loss) else 1e12))
            if rec.left() <= 0:
                return
        opt.tell(sols)


def run_tpe(prob, rec: Recorder, seed: int) -> None:
    import jax.numpy as jnp
    import optuna

    from tuning.params import to_theta

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    ev = _single(prob)
    study = optuna.create_study(sampler=optuna.samplers.TPESampler(seed=seed))

    def objective(trial):
        per = {}
        for group, part in _parts(prob):
            sp, base = part.space, part.base
            pre = "" if group is None else group + ":"
            vals = {}
            for name in sp.tuned:
                lo, hi = getattr(sp, name)
                if name == "poles":
                    ps = sorted(trial.suggest_float(f"{pre}pole_{i}", lo, hi) for i in range(np.size(base.poles)))
                    vals[name] = jnp.asarray(ps)
                else:
                    vals[name] = jnp.asarray(trial.suggest_float(pre + name, lo, hi, log=name in ("k", "e_max", "R")))
            try:
                per[group] = to_theta(base._replace(**vals), sp)
            except ValueError:
                rec.add(math.inf, False)
                return 1e12
        loss, ok = ev(_assemble(per))
        rec.add(loss, ok)
        return loss if math.isfinite(loss) else 1e12

    while rec.left() > 0:
        study.optimize(objective, n_trials=1)


def run_ours(prob, cfg, rec: Recorder, method: str, seed: int) -> None:
    import dataclasses

    from tuning.population import population_blocks, population_search, uniform_explorer
    from tuning.tune import HYBRID_POPULATION_SHARE, optimiser_settings, restart_starts
    from tuning.tuner import optimise

    t = cfg.tuning
    s = optimiser_settings(cfg)
    data, theta0 = prob.data(), prob.theta0()
    deadline = rec.t0 + rec.budget_s

    def on_step(h):
        ok = np.asarray(h["ok"], bool)
        loss = np.asarray(h["loss"], np.float64)
        good = ok & np.isfinite(loss)
        rec.add(float(np.min(loss[good])) if good.any() else math.inf, bool(good.any()), n=loss.size)

    if method == "gradient":
        s = dataclasses.replace(s, steps=10**6, patience=10**6)
        optimise(prob.loss, restart_starts(theta0, s.restarts, s.restart_spread, seed), data, s,
                 certified=prob.certified, progress=False, on_step=on_step, deadline=deadline)
        return
    share = rec.budget_s if method == "population" else HYBRID_POPULATION_SHARE * rec.budget_s
    pop = population_search(prob.loss, prob.certified, theta0, data, popsize=t.population, generations=10**6,
                            sigma0=t.sigma0, seed=seed, budget_s=share, keep=s.restarts,
                            explore=uniform_explorer(theta0), explore_generations=t.explore_generations,
                            restarts=t.population_restarts, growth=t.population_growth,
                            blocks=population_blocks(prob, t),
                            evaluate=_batched(prob, t.population), on_generation=lambda h: rec.add(h["best_loss"], math.isfinite(h["best_loss"]), n=h["lam"]))
    if method == "population" or rec.left() <= 0:
        return
    from tuning.population import flatten, unflatten

    seeds = [x for _, x in pop.top] or [flatten(theta0)]
    while len(seeds) < s.restarts:
        seeds.append(seeds[len(seeds) % len(pop.top or [0])] + 1e-3 * np.random.default_rng(len(seeds)).standard_normal(seeds[0].size))
    s = dataclasses.replace(s, steps=10**6, patience=10**6)
    optimise(prob.loss, unflatten(np.stack(seeds[:s.restarts]), theta0), data, s, certified=prob.certified,
             progress=False, on_step=on_step, deadline=deadline)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.tuners", description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("--budget-s", type=float, default=120.0)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    ap.add_argument("--marks", type=float, nargs="+", default=[30.0, 120.0], help="times at which to read the curves")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--out", default="runs/bench/tuners")
    ap.add_argument("--schedule", type=int, default=1, metavar="G",
                    help="tune a gain schedule: one parameter set per group of G groups of distances "
                         "(tuning.schedule; 8 numbers per group)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.schedule > 1 and "gradient" in args.methods:
        ap.error("--schedule: the gradient method's random restarts take one parameter set only (use hybrid)")

    from ngmpc_jax.hostdevices import use_host_devices

    use_host_devices()
    import ngmpc_jax as ng
    from tuning.problem import make_problem

    from tuning.population import flatten
    from tuning.schedule import make_schedule

    try:
        cfg = ng.load_config(args.config, args.overrides)
        # one objective for every lane: the options' smooth forms where a lane takes gradients
        smooth = any(m in ("gradient", "hybrid") for m in args.methods)
        prob = (make_problem(cfg, smooth=smooth) if args.schedule == 1
                else make_schedule(cfg, args.schedule, smooth=smooth))
    except (ng.ConfigError, OSError) as e:
        print(f"python -m benchmarks.tuners: {e}", file=sys.stderr)
        return 2
    n = int(flatten(prob.theta0()).size)
    curves = {m: {} for m in args.methods}
    for seed in args.seeds:
        for m in args.methods:
            if m in ("hybrid", "population"):   # compiled before the clock starts, as the peers' evaluator
                _batched(prob, cfg.tuning.population)
            elif m != "gradient":
                _single(prob)
            rec = Recorder(args.budget_s)
            if m in ("hybrid", "population", "gradient"):
                run_ours(prob, cfg, rec, m, seed)
            else:
                {"random": run_random, "cmaes": run_cmaes, "tpe": run_tpe}[m](prob, rec, seed)
            curves[m][seed] = {"curve": rec.curve, "evaluations": rec.evals, "best": rec.best}
            print(f"tuners: {m} seed {seed}: best {rec.best:.6g} after {rec.evals} evaluations", file=sys.stderr,
                  flush=True)
    summary = _summarise(curves, args.marks)
    out = {"benchmark": "tuners", "config": args.config, "overrides": args.overrides, "schedule_groups": args.schedule,
           "n_numbers": n, "budget_s": args.budget_s,
           "seeds": args.seeds, "compile_s": COMPILE_S, "summary": summary, **machine()}
    folder = Path(args.out)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "tuners.json").write_text(json.dumps({**out, "curves": curves}))
    _plot(folder / "tuners.png", curves, f"{Path(args.config).name}: {n} tuned numbers")
    text = "; ".join(f"{m}: " + ", ".join(f"{k} {v:.5g}" for k, v in d["median_best_at"].items())
                     for m, d in summary.items() if not m.startswith("_"))
    return emit(out, args.json, text)


def best_at(curve, t: float) -> float:
    b = math.inf
    for ti, bi in curve:
        if ti > t:
            break
        b = bi
    return b


def _summarise(curves: dict, marks) -> dict:
    out = {}
    for m, by_seed in curves.items():
        out[m] = {"median_best_at": {f"{t:g}s": float(np.median([best_at(c["curve"], t) for c in by_seed.values()]))
                                     for t in marks},
                  "median_evaluations": float(np.median([c["evaluations"] for c in by_seed.values()]))}
    peers = [m for m in out if m in ("random", "cmaes", "tpe")]
    if peers:
        last = f"{max(marks):g}s"
        target = min(out[m]["median_best_at"][last] for m in peers)
        best_peer = min(peers, key=lambda m: out[m]["median_best_at"][last])
        for m, by_seed in curves.items():
            times = [next((t for t, b in c["curve"] if b <= target), math.inf) for c in by_seed.values()]
            out[m]["median_time_to_best_peer_final_s"] = float(np.median(times))
        out["_target"] = {"best_peer": best_peer, "loss": target,
                          "its_time_s": out[best_peer]["median_time_to_best_peer_final_s"]}
    return out


def _plot(path, curves, title) -> None:
    from ngmpc_jax.plotting import plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    finite = [b for by in curves.values() for c in by.values() for _, b in c["curve"] if math.isfinite(b)]
    floor = min(finite) if finite else 0.0
    for m, by_seed in curves.items():
        grid = np.linspace(0, max(t for c in by_seed.values() for t, _ in c["curve"] or [(1, 0)]), 400)
        vals = np.array([[best_at(c["curve"], t) for t in grid] for c in by_seed.values()])
        med = np.median(vals, axis=0)
        ax.plot(grid, med - floor + 1e-6, label=m,
                lw=2.0 if m.split(" ")[0] in ("hybrid", "population", "gradient") else 1.2)
    ax.set_yscale("log")
    ax.set_xlabel("wall time [s] (each evaluator compiled beforehand)")
    ax.set_ylabel(f"best certified objective - {floor:.6g}")
    ax.set_title(title + " (median over seeds)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
