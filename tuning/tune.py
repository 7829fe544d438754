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

__all__ = ["TuneOutcome", "tune", "certify", "cmpc_config", "with_params", "optimiser_settings", "evaluate"]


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
    return replace(cfg, {"nonlinear_gain.k": float(p.k), "nonlinear_gain.e_max": float(p.e_max), "mpc.R": float(p.R),
                         "mpc.alpha": float(p.alpha), "observer.poles": [float(x) for x in np.asarray(p.poles)]})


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


def _terms(fn, prob: TuningProblem, p: Params) -> dict:
    loss, terms = fn(p, prob.data())
    return {k: float(v) for k, v in terms._asdict().items()}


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


def tune(cfg: Config, *, progress: bool = True, evaluate_holdout: bool = True, log=print) -> TuneOutcome:
    """Tune ``cfg`` (module docstring). ``log`` receives one-line progress notes."""
    t0 = time.perf_counter()
    prob = make_problem(cfg)
    s = optimiser_settings(cfg)
    data = prob.data()
    theta0 = restart_starts(prob.theta0(), s.restarts, s.restart_spread, cfg.tuning.seed)
    t_setup = time.perf_counter() - t0
    res = optimise(prob.loss, theta0, data, s, certified=prob.certified, progress=progress)
    fell_back = not math.isfinite(res.loss)
    tuned = prob.base if fell_back else prob.params(res.theta)
    tuned = Params(*(np.asarray(x, np.float64) for x in tuned))
    t1 = time.perf_counter()
    cert0 = certify(cfg, prob.base)
    cert = certify(cfg, tuned)
    tuned_cfg = with_params(cfg, tuned)
    terms_of = jax.jit(prob.loss_of_params)  # one compile for both
    obj0, obj1 = _terms(terms_of, prob, prob.base), _terms(terms_of, prob, tuned)
    t_cert = time.perf_counter() - t1
    before = after = None
    t2 = time.perf_counter()
    if evaluate_holdout:
        before = evaluate(cfg, prob.base, progress=progress)
        after = evaluate(tuned_cfg, tuned, progress=progress)
    t_eval = time.perf_counter() - t2
    stacked = {k: np.stack([h["theta"][k] for h in res.history]) for k in res.history[0]["theta"]}
    phys = jax.jit(jax.vmap(jax.vmap(prob.params)))(stacked)
    cols = [np.asarray(getattr(phys, n), np.float64).reshape(len(res.history), s.restarts, -1)
            for n in prob.space.tuned]
    param_history = np.concatenate(cols, axis=-1)
    timing = {"setup_s": t_setup, "compile_s": res.compile_s, "optimise_s": res.wall_s - res.compile_s,
              "certify_s": t_cert, "holdout_s": t_eval, "total_s": time.perf_counter() - t0,
              "steps_run": res.steps_run, "gradient_mode": res.mode, "devices": len(jax.devices())}
    return TuneOutcome(prob.base, tuned, tuned_cfg, res, obj0, obj1, cert0, cert, before, after,
                       param_columns(prob), timing, fell_back, param_history)
