"""``ngmpc tune`` as a library call: tune, certify, evaluate on held-out draws.

:func:`tune` runs the gradient tuner of :mod:`tuning.tuner` on the problem of
:mod:`tuning.problem`, then

* certifies the result independently of the traced objective, in NumPy float64
  (:func:`ngmpc_jax.certification.certify`);
* evaluates the start (the config's gains, Table 1 for ``configs/paper.toml``) and the
  tuned gains with the exact metrics on the nominal plant at every distance, and by a
  Monte Carlo of ``tuning.holdout_n`` perturbed plants drawn from ``tuning.holdout_seed``,
  a seed the tuner never saw, with the real quantisers.
"""

from __future__ import annotations

import dataclasses
import math
import time

import jax
import numpy as np

from ngmpc_jax.certification import certify
from ngmpc_jax.config import Config, ConfigError, replace
from ngmpc_jax.design import Params

from .problem import TuningProblem, make_problem
from .tuner import OptimiserSettings, TuneResult, optimise, restart_starts

__all__ = ["TuneOutcome", "tune", "run_tuner", "certify", "cmpc_config", "with_params", "optimiser_settings",
           "evaluate", "choose_batch", "validate", "batch_key", "validation_config"]


def optimiser_settings(cfg: Config) -> OptimiserSettings:
    return OptimiserSettings.from_config(cfg.tuning)


def cmpc_config(cfg: Config) -> Config:
    """The config ``ngmpc tune --controller cmpc`` tunes: CMPC is NG-CMPC with ``k = 0`` (``k_nl = 1``),
    so ``nonlinear_gain.k = 0`` and ``k`` and ``e_max`` (which then do nothing) left out of
    ``tuning.tuned``; the tuned config runs as CMPC under either name."""
    names = [n for n in cfg.tuning.tuned if n not in ("k", "e_max")]
    if not names:
        raise ConfigError(f"tuning.tuned = {list(cfg.tuning.tuned)}: CMPC has no k or e_max to tune; name at least "
                          "one of R, alpha, poles")
    return replace(cfg, {"nonlinear_gain.k": 0.0, "tuning.tuned": names})


def with_params(cfg: Config, p: Params) -> Config:
    """``cfg`` with k, e_max, R, alpha and the observer poles of ``p`` (validated again)."""
    from ngmpc_jax.controllers.dmpc import anti_hunting_values

    return replace(cfg, {"nonlinear_gain.k": float(p.k), "nonlinear_gain.e_max": float(p.e_max), "mpc.R": float(p.R),
                         "mpc.alpha": float(p.alpha), "observer.poles": [float(x) for x in np.asarray(p.poles)],
                         **anti_hunting_values(cfg, p)})


def evaluate(cfg: Config, p: Params, *, progress: bool = False) -> dict:
    """Exact metrics on the nominal plant per distance, and the held-out Monte Carlo summary."""
    from ngmpc_jax.experiment import simulate

    from .montecarlo import run_montecarlo, summarise

    nominal = simulate(cfg, trajectories=True)["results"]
    mc = run_montecarlo(cfg, p, cfg.tuning.holdout_n, cfg.tuning.holdout_seed, progress=progress)
    summary = summarise(mc, controller="ng-cmpc", config=cfg.source, package_version="")
    return {"nominal": nominal, "montecarlo": summary, "envelope": mc.envelope}


@dataclasses.dataclass
class TuneOutcome:
    start: Params
    tuned: Params
    tuned_config: Config
    result: TuneResult
    objective_start: dict         # Terms of the start on the training batch
    objective_tuned: dict
    certification_start: dict
    certification: dict
    before: dict                  # evaluate() of the start
    after: dict
    names: list                   # history column names (one per tuned number)
    timing: dict
    fell_back: bool               # no certified iterate: the start is returned
    param_history: np.ndarray     # (steps, restarts, len(names)) physical values per step
    population: object = None     # the population search (tuning.method population or hybrid), else None
    generalisation: dict | None = None  # tuning.generalisation: held-out and widened plants, three gain sets
    batches: list | None = None   # tuning.batches > 1: one row per search (choose_batch), the kept one marked


def _terms(fn, prob: TuningProblem, p: Params) -> dict:
    loss, terms = fn(p, prob.data())
    return {k: float(v) for k, v in terms._asdict().items()}


def _start_and_tuned_terms(prob: TuningProblem, res, pop, fell_back: bool) -> tuple[dict, dict]:
    """The objective's terms of the start and of the tuned gains on the training batch.

    With a population search its batched evaluator is compiled already: both go through it in
    one call (padded to the population size), not through a second compiled objective.
    """
    if pop is None:
        terms_of = jax.jit(prob.loss_of_params)  # one compile for both
        tuned = prob.base if fell_back else prob.params(res.theta)
        return _terms(terms_of, prob, prob.base), _terms(terms_of, prob, tuned)
    from .population import flatten, unflatten

    theta0 = prob.theta0()
    x0 = flatten(theta0)
    x1 = x0 if fell_back else flatten(res.theta, theta0)  # the hybrid's theta has jax's (sorted) key order
    lam = pop.history[0]["lam"] if pop.history else 0   # the compiled shape (restarts evaluate in pieces of it)
    X = np.stack([x0, x1] + [x1] * (lam - 2))
    _, _, aux = pop.evaluate(unflatten(X, theta0), prob.data())
    row = lambda i: {k: float(np.asarray(v)[i]) for k, v in aux._asdict().items()}  # noqa: E731
    return row(0), row(1)


def param_columns(prob: TuningProblem) -> list[str]:
    names = []
    for name in prob.space.tuned:
        if name == "poles":
            names += [f"pole_{i}" for i in range(np.size(prob.base.poles))]
        else:
            names.append(name)
    return names


def param_row(prob: TuningProblem, p: Params) -> list[float]:
    row = []
    for name in prob.space.tuned:
        row += [float(x) for x in np.atleast_1d(np.asarray(getattr(p, name)))]
    return row


HYBRID_POPULATION_SHARE = 0.5   # of a wall-time budget, for the hybrid's population phase


def run_tuner(prob: TuningProblem, cfg: Config, *, progress: bool = False, budget_s: float | None = None):
    """The configured tuner (``tuning.method``) on ``prob``: ``(TuneResult, PopulationResult | None)``.

    ``gradient``: optax from the start and ``restarts - 1`` random restarts. ``population``:
    CMA-ES, one batched rollout per generation. ``hybrid``: the population search, then the
    gradient tuner from its ``restarts`` best distinct certified candidates. ``budget_s``
    bounds the population phase's wall time (the benchmark's equal-time comparison).
    """
    from .population import batched_loss, flatten, population_blocks, population_search, uniform_explorer, unflatten

    t = cfg.tuning
    s = optimiser_settings(cfg)
    data = prob.data()
    theta0 = prob.theta0()
    t0 = time.perf_counter()
    deadline = None if budget_s is None else t0 + budget_s
    if t.method == "gradient":
        starts = restart_starts(theta0, s.restarts, s.restart_spread, t.seed)
        return optimise(prob.loss, starts, data, s, certified=prob.certified, progress=progress,
                        deadline=deadline), None
    pop_budget = budget_s if (budget_s is None or t.method == "population") else HYBRID_POPULATION_SHARE * budget_s
    evaluate = batched_loss(prob.loss, prob.certified)
    pop = population_search(prob.loss, prob.certified, theta0, data, popsize=t.population, generations=t.generations,
                            sigma0=t.sigma0, seed=t.seed, budget_s=pop_budget, keep=s.restarts, progress=progress,
                            explore=uniform_explorer(theta0), explore_generations=t.explore_generations,
                            restarts=t.population_restarts, growth=t.population_growth,
                            blocks=population_blocks(prob, t),
                            evaluate=evaluate)
    if t.method == "population":
        return _population_as_result(pop, theta0), pop
    # hybrid: the gradient tuner from the population's best distinct certified candidates (the start if none)
    seeds = [x for _, x in pop.top] or [flatten(theta0)]
    while len(seeds) < s.restarts:
        seeds.append(seeds[len(seeds) % len(pop.top or [0])])
    starts = unflatten(np.stack(seeds[:s.restarts]), theta0)
    res = optimise(prob.loss, starts, data, s, certified=prob.certified, progress=progress, deadline=deadline)
    if not res.loss <= pop.loss:  # the refinement never went below the population's best: keep that
        res = res._replace(theta=pop.theta, loss=pop.loss, restart=-1, step=-1)
    return res, pop


def _population_as_result(pop, theta0: dict) -> TuneResult:
    """A population search in the gradient tuner's result shape: one 'restart', one row per generation."""
    from .population import unflatten

    hist = [{"step": h["generation"], "loss": np.asarray([h["best_loss"]]),
             "theta": {k: np.asarray(v)[None] for k, v in unflatten(h["theta"], theta0).items()},
             "ok": np.asarray([np.isfinite(h["best_loss"])]), "aux": None} for h in pop.history]
    return TuneResult(theta=pop.theta, loss=pop.loss, restart=0, step=len(pop.history) - 1, history=hist,
                      best_loss=np.asarray([pop.loss]), stopped_early=False, steps_run=pop.generations,
                      compile_s=pop.compile_s, wall_s=pop.wall_s, mode="population")


@dataclasses.dataclass
class _Search:
    """One of ``tuning.batches`` searches: its batch seed, problem and result."""

    seed: int
    prob: TuningProblem
    res: TuneResult
    pop: object
    fell_back: bool
    tuned: Params
    setup_s: float


def _search(cfg: Config, seed: int, *, progress: bool, log) -> _Search:
    c = cfg if seed == cfg.tuning.seed and cfg.tuning.batches == 1 else replace(
        cfg, {"tuning.seed": seed, "tuning.batches": 1})
    t0 = time.perf_counter()
    prob = make_problem(c)
    setup_s = time.perf_counter() - t0
    res, pop = run_tuner(prob, c, progress=progress)
    if res.stopped_early:
        log(f"tune: stopped after {res.steps_run} of {c.tuning.steps} steps: no restart improved by "
            f"{c.tuning.rel_tol:g} (relative) in {c.tuning.patience} steps")
    fell_back = not math.isfinite(res.loss)
    tuned = prob.base if fell_back else prob.params(res.theta)
    tuned = Params(*(None if x is None else np.asarray(x, np.float64) for x in tuned))
    return _Search(seed, prob, res, pop, fell_back, tuned, setup_s)


def validation_config(cfg: Config) -> Config:
    """The validation Monte Carlo's config: on the physics plant the batch's friction
    (``tuning.batch_friction``: exact stick/slip where the search ran it), no envelope."""
    sets = {"montecarlo.envelope_scenarios": 0}
    if cfg.plant.kind == "physics":
        sets["physics_plant.friction"] = cfg.tuning.batch_friction
    return replace(cfg, sets)


def validate(cfg: Config, search: _Search, *, progress: bool = False) -> dict:
    """One search's row: its gains on ``tuning.validation_n`` plants from ``tuning.validation_seed``
    (:func:`validation_config`), the exact rules and the real quantisers at every distance."""
    from .montecarlo import run_montecarlo, summarise

    t = cfg.tuning
    vcfg = validation_config(cfg)
    mc = run_montecarlo(with_params(vcfg, search.tuned), search.tuned, t.validation_n, t.validation_seed,
                        progress=progress, log=lambda m: None)
    m = summarise(mc, controller="ng-cmpc", config=cfg.source, package_version="")
    loss = float(search.res.loss)
    return {"seed": search.seed, "objective": loss if math.isfinite(loss) else None, "fell_back": search.fell_back,
            "validation_failure_rate": m["failure_rate"], "validation_failures": m["failures"],
            "validation_settling_p95_s": m["metrics"]["settling_time_s"]["p95"], "validation_wall_s": mc.wall_s}


def batch_key(row: dict) -> tuple:
    """The order of :func:`choose_batch`: certified before fallen back (a search that found no certified
    gains returns the start's), then fewer validation failures, then the lower settling p95."""
    ts = row["validation_settling_p95_s"]
    return (row["fell_back"], row["validation_failure_rate"], math.inf if ts is None else ts)


def _row_text(row: dict, n: int) -> str:
    ts = row["validation_settling_p95_s"]
    return (f"tune: batch seed {row['seed']}: gains fail on {100 * row['validation_failure_rate']:.2f} % of {n} "
            f"validation plants (hunting {row['validation_failures'].get('hunting', 0)}), settling p95 "
            f"{'-' if ts is None else f'{ts:.3f}'} s"
            + (" (no certified gains: the start's)" if row["fell_back"] else ""))


def choose_batch(cfg: Config, searches, *, progress: bool = False, log=None) -> tuple[int, list[dict], _Search]:
    """The search whose gains fail on the fewest of ``tuning.validation_n`` plants from
    ``tuning.validation_seed`` (:func:`batch_key`; ties: the first), one row per search
    (:func:`validate`), and that search.

    A batch of ``tuning.n_plants`` plants can mislead a search (on the physics plant, one batch of
    16 misled its search for four of nine seeds: docs/physics-plant.md), and the training
    objectives of different batches are not comparable; a larger Monte Carlo of other plants
    tells the searches apart. It is not the held-out one (``tuning.holdout_seed``), which stays
    unseen by the choice. ``searches`` may be any iterable: :func:`tune` passes a generator, so
    that only the best search so far and the one being validated stay in memory.
    """
    log = log or (lambda msg: None)
    rows, best, best_i = [], None, -1
    for i, s in enumerate(searches):
        rows.append(validate(cfg, s, progress=progress))
        log(_row_text(rows[-1], cfg.tuning.validation_n))
        if best is None or batch_key(rows[-1]) < batch_key(rows[best_i]):
            best, best_i = s, i   # the others' problems and compiled programs go with them
        del s
    for i, r in enumerate(rows):
        r["kept"] = i == best_i
    return best_i, rows, best


def tune(cfg: Config, *, progress: bool = True, evaluate_holdout: bool = True, log=None) -> TuneOutcome:
    """Tune ``cfg`` (module docstring). ``log`` receives one-line progress notes (none by default).

    With ``tuning.batches`` > 1, one search per batch seed (``tuning.seed``, ``seed + 1``, ...),
    each validated as it ends by :func:`choose_batch` (the best so far stays, the others are
    dropped: memory holds two searches at most); the outcome's objective, history and population
    are that search's, and ``batches`` lists them all."""
    log = log or (lambda msg: None)
    t0 = time.perf_counter()
    seeds = [cfg.tuning.seed + i for i in range(cfg.tuning.batches)]
    sums = dict.fromkeys(("setup_s", "compile_s", "wall_s", "population_s", "population_compile_s",
                          "evaluations"), 0.0)

    def searches():
        for i, seed in enumerate(seeds):
            if len(seeds) > 1:
                log(f"tune: search {i + 1} of {len(seeds)}, on the batch of tuning.seed = {seed}")
            s = _search(cfg, seed, progress=progress, log=log)
            for key, v in (("setup_s", s.setup_s), ("compile_s", s.res.compile_s), ("wall_s", s.res.wall_s)):
                sums[key] += v
            if s.pop is not None:
                sums["population_s"] += s.pop.wall_s
                sums["population_compile_s"] += s.pop.compile_s
                sums["evaluations"] += s.pop.evaluations
            yield s
            del s   # not held while the next search runs

    batches, t_val = None, 0.0
    if len(seeds) == 1:
        chosen = next(searches())
    else:
        _, batches, chosen = choose_batch(cfg, searches(), progress=progress, log=log)
        t_val = sum(r["validation_wall_s"] for r in batches)
        log(f"tune: kept the search on the batch of tuning.seed = {chosen.seed}")
    prob, res, pop, fell_back, tuned = chosen.prob, chosen.res, chosen.pop, chosen.fell_back, chosen.tuned
    t1 = time.perf_counter()
    cert0 = certify(cfg, prob.base)
    cert = certify(cfg, tuned)
    tuned_cfg = with_params(cfg, tuned)
    obj0, obj1 = _start_and_tuned_terms(prob, res, pop, fell_back)
    t_cert = time.perf_counter() - t1
    before = after = None
    t2 = time.perf_counter()
    general = None
    if evaluate_holdout:
        from .generalisation import generalisation

        before = evaluate(cfg, prob.base, progress=progress)
        after = evaluate(tuned_cfg, tuned, progress=progress)
        log("tune: the start, the start with k = 0 and the tuned gains on held-out and widened plants")
        general = generalisation(cfg, prob.base, tuned, held_out={"start": before["montecarlo"],
                                                                  "tuned": after["montecarlo"]}, progress=progress)
    t_eval = time.perf_counter() - t2
    stacked = {k: np.stack([h["theta"][k] for h in res.history]) for k in res.history[0]["theta"]}
    phys = jax.jit(jax.vmap(jax.vmap(prob.params)))(stacked)
    R = int(np.shape(res.history[0]["loss"])[0])
    cols = [np.asarray(getattr(phys, n), np.float64).reshape(len(res.history), R, -1) for n in prob.space.tuned]
    param_history = np.concatenate(cols, axis=-1)
    # times summed over the searches; steps_run, generations and evaluations are the kept search's
    timing = {"setup_s": sums["setup_s"], "compile_s": sums["compile_s"],
              "optimise_s": sums["wall_s"] - sums["compile_s"],
              "certify_s": t_cert, "holdout_s": t_eval, "total_s": time.perf_counter() - t0,
              "steps_run": res.steps_run, "gradient_mode": res.mode, "devices": len(jax.devices()),
              "method": cfg.tuning.method, "batches": len(seeds), "validation_s": t_val}
    if pop is not None:
        timing.update(population_s=sums["population_s"], population_compile_s=sums["population_compile_s"],
                      generations=pop.generations, evaluations=pop.evaluations,
                      evaluations_all_searches=int(sums["evaluations"]))
    return TuneOutcome(prob.base, tuned, tuned_cfg, res, obj0, obj1, cert0, cert, before, after,
                       param_columns(prob), timing, fell_back, param_history, pop, general, batches)
