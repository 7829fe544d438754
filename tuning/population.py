"""Population search in one batch: CMA-ES whose every generation is one batched rollout.

A black-box tuner evaluates one candidate at a time; here a whole generation of ``lambda``
parameter sets runs as ONE closed-loop call (the candidates batched over the scenario axis:
``jax.vmap`` of :meth:`tuning.problem.TuningProblem.loss`), so a generation of 64 candidates
costs a few times one evaluation, not 64.

The search is CMA-ES (Hansen's (mu/mu_w, lambda) form with cumulative step-size
adaptation and rank-one and rank-mu covariance updates, "The CMA Evolution Strategy: A
Tutorial", 2016, default constants) on the tuner's unconstrained ``theta``
(:mod:`tuning.params`), so no bound handling is needed. It is a few dozen lines of NumPy on
the host (the search's own arithmetic is O(n^2) per candidate for ``n`` tuned numbers);
the expensive part, the batched evaluation, is jitted once. A candidate counts only if it is
certified (:meth:`TuningProblem.certified`), exactly as in the gradient tuner.

Two additions to the plain search, both measured in docs/tuners.md: IPOP restarts (a run
that has converged starts again from the start with twice the population, evaluated in
pieces of the first so that nothing compiles again), which took the paper's 16-number
schedule out of the basin two seeds of three had settled in; and, for a gain schedule, whose
objective is a sum over its distance groups, one search per group sampled together
(:class:`BlockCMAES`), so that 32 numbers cost about what 8 do.

:func:`hybrid` runs the population search first and refines its best distinct certified
candidates with the gradient tuner (:func:`tuning.tuner.optimise`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["CMAES", "PopulationResult", "population_search", "flatten", "unflatten", "batched_loss",
           "uniform_explorer", "converged", "Blocks", "BlockCMAES",
           "population_blocks"]


class CMAES:
    """Hansen's CMA-ES (tutorial defaults), NumPy float64, deterministic for a seed."""

    def __init__(self, x0, sigma0: float, popsize: int | None = None, seed: int = 0):
        x0 = np.asarray(x0, np.float64)
        n = x0.size
        self.n = n
        self.lam = int(popsize or 4 + int(3 * math.log(n)))
        self.mu = self.lam // 2
        w = math.log(self.mu + 0.5) - np.log(np.arange(1, self.mu + 1))
        self.w = w / w.sum()
        self.mueff = 1.0 / np.sum(self.w**2)
        self.cc = (4 + self.mueff / n) / (n + 4 + 2 * self.mueff / n)
        self.cs = (self.mueff + 2) / (n + self.mueff + 5)
        self.c1 = 2 / ((n + 1.3) ** 2 + self.mueff)
        self.cmu = min(1 - self.c1, 2 * (self.mueff - 2 + 1 / self.mueff) / ((n + 2) ** 2 + self.mueff))
        self.damps = 1 + 2 * max(0.0, math.sqrt((self.mueff - 1) / (n + 1)) - 1) + self.cs
        self.chi_n = math.sqrt(n) * (1 - 1 / (4 * n) + 1 / (21 * n * n))
        self.mean, self.sigma = x0.copy(), float(sigma0)
        self.pc, self.ps = np.zeros(n), np.zeros(n)
        self.C, self.B, self.D = np.eye(n), np.eye(n), np.ones(n)
        self.generation = 0
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 17]))

    @property
    def window(self) -> int:
        """Generations over which :func:`converged` looks for progress: ``10 + ceil(30 n / lambda)``."""
        return 10 + math.ceil(30 * self.n / self.lam)

    def stuck(self) -> bool:
        """The steps below 1e-8 in every direction, or the covariance's condition number past 1e14."""
        return bool(self.sigma * self.D.max() < 1e-8 or (self.D.max() / self.D.min()) ** 2 > 1e14)

    def ask(self) -> np.ndarray:
        """``(lambda, n)`` candidates."""
        z = self.rng.standard_normal((self.lam, self.n))
        return self.mean + self.sigma * (z * self.D) @ self.B.T

    def tell(self, X: np.ndarray, f: np.ndarray) -> None:
        """Update from the candidates ``X`` and their values ``f`` (lower is better; non-finite last)."""
        if self.stuck():   # converged to the floating-point floor: updating further only breeds round-off
            return
        f = np.where(np.isfinite(f), f, np.inf)
        order = np.argsort(f, kind="stable")[: self.mu]
        old = self.mean
        self.mean = self.w @ X[order]
        yw = (self.mean - old) / self.sigma
        c_inv_sqrt = self.B @ np.diag(1.0 / self.D) @ self.B.T
        self.ps = (1 - self.cs) * self.ps + math.sqrt(self.cs * (2 - self.cs) * self.mueff) * (c_inv_sqrt @ yw)
        self.generation += 1
        norm_ps = float(np.linalg.norm(self.ps))
        hsig = norm_ps / math.sqrt(1 - (1 - self.cs) ** (2 * self.generation)) / self.chi_n < 1.4 + 2 / (self.n + 1)
        self.pc = (1 - self.cc) * self.pc + hsig * math.sqrt(self.cc * (2 - self.cc) * self.mueff) * yw
        art = (X[order] - old) / self.sigma
        self.C = ((1 - self.c1 - self.cmu) * self.C
                  + self.c1 * (np.outer(self.pc, self.pc) + (1 - hsig) * self.cc * (2 - self.cc) * self.C)
                  + self.cmu * (art.T * self.w) @ art)
        self.sigma *= math.exp(min(1.0, (self.cs / self.damps) * (norm_ps / self.chi_n - 1)))
        self.C = 0.5 * (self.C + self.C.T)
        d2, self.B = np.linalg.eigh(self.C)
        self.D = np.sqrt(np.maximum(d2, 1e-300))


def _leaves(tree, path=()):
    """``(path, leaf)`` of a (nested) theta dict, in the dicts' key order."""
    if isinstance(tree, dict):
        for k, v in tree.items():
            yield from _leaves(v, path + (k,))
    else:
        yield path, tree


def flatten(theta: dict, like: dict | None = None) -> np.ndarray:
    """A theta dict (no leading axis; dicts may nest, as a gain schedule's do) as one vector, in
    the key order of ``like`` (default: ``theta``'s own). Pass the tree that :func:`unflatten`
    will be given: ``jax.tree.map`` returns dicts with their keys sorted, so a theta that went
    through it (the gradient tuner's) is in another order than ``theta0``."""
    leaves = dict(_leaves(theta))
    paths = leaves if like is None else [p for p, _ in _leaves(like)]
    return np.concatenate([np.atleast_1d(np.asarray(leaves[p], np.float64)).ravel() for p in paths])


def unflatten(X: np.ndarray, like: dict) -> dict:
    """``(..., n)`` vectors back into a theta dict shaped like ``like`` (with the leading axes of ``X``)."""
    X = np.asarray(X, np.float64)
    lead = X.shape[:-1]
    i = 0

    def build(tree):
        nonlocal i
        if isinstance(tree, dict):
            return {k: build(v) for k, v in tree.items()}
        shape = np.shape(tree)
        size = int(np.prod(shape)) if shape else 1
        out = jnp.asarray(X[..., i:i + size].reshape(lead + shape))
        i += size
        return out

    return build(like)


def uniform_explorer(theta0: dict, poles_key: str = "poles") -> Callable:
    """``(rng, n) -> (n, dim)``: candidates spread over the whole search space.

    Every squashed number (:mod:`tuning.params`) is ``logit(U)``, ``U`` uniform: uniform inside
    its bounds (log-uniform for the log-scaled ones); the observer poles' softmax logits are
    ``N(0, 1.5^2)``, which spreads sorted, distinct poles over their interval.
    """
    sizes = [(path[-1], int(np.size(v))) for path, v in _leaves(theta0)]

    def draw(rng, n):
        cols = []
        for k, size in sizes:
            if k == poles_key:
                cols.append(rng.normal(0.0, 1.5, (n, size)))
            else:
                u = rng.uniform(1e-3, 1 - 1e-3, (n, size))
                cols.append(np.log(u) - np.log1p(-u))
        return np.concatenate(cols, axis=1)

    return draw


MAX_POPULATION = 4096   # the largest generation a restart grows to (the config's bound on tuning.population)
CHUNK = 4   # candidates per vectorised piece of a generation (module of batched_loss)


def batched_loss(loss: Callable, certified: Callable, devices=None, chunk: int = CHUNK) -> Callable:
    """``(thetas, data) -> (losses (P,), certified (P,), aux)``: one jitted call for ``P`` candidates.

    The candidates are spread over ``devices`` (default: every device): each device runs the
    one-device program on its share (:func:`ngmpc_jax.sharding.per_device`), the data (the
    scenario batch) copied to each. On this project's 2-core CPU with two host devices a
    generation of 24 takes half the time it takes on one.

    The same numbers on any number of devices, bit for bit: XLA's CPU code gives a candidate's
    objective bits that depend on how many candidates one vectorised call holds (24 at once
    against 12 at once differed by 1.9e-12, paper.toml). So every device evaluates its share as
    a loop (``lax.map``) over pieces of ``chunk`` candidates, ``vmap`` inside each, and a
    generation is padded with copies of its last candidate to a whole number of pieces per
    device (cut off afterwards): the pieces, and so the numbers, do not depend on the device
    count. It is not one partitioned program (``shard_map``, as until 2026-12-24): XLA compiles
    that differently from the one-device program, and on ``configs/physics.toml`` 23 of 24 losses
    differed from one device's by up to 5.5e-14.

    On several CPU devices the program is traced inside
    :func:`ngmpc_jax.stability.one_matrix_per_call`, so the objective's eigenvalues come one
    matrix per LAPACK call: a batched ``geev`` inside two host devices' programs deadlocked the
    intra-op thread pool, which is why this once ran on one device on a CPU.
    """
    from ngmpc_jax import sharding
    from ngmpc_jax.stability import one_matrix_per_call

    def one(theta, data):
        value, aux = loss(theta, data)
        return value, certified(aux), aux

    piece = jax.vmap(one, in_axes=(0, None))

    def local(thetas, data):   # this device's candidates, a multiple of chunk
        pieces = jax.tree.map(lambda a: a.reshape((a.shape[0] // chunk, chunk) + a.shape[1:]), thetas)
        out = jax.lax.map(lambda t: piece(t, data), pieces)
        return jax.tree.map(lambda a: a.reshape((-1,) + a.shape[2:]), out)

    devs = list(jax.devices() if devices is None else devices)
    mesh = sharding.batch_mesh(devs)
    run = jax.jit(local)

    def call(thetas, data):
        P = int(np.shape(jax.tree.leaves(thetas)[0])[0])
        per = -(-P // len(devs))
        per = -(-per // chunk) * chunk
        thetas = sharding.pad_batch(thetas, per * len(devs) - P)
        if len(devs) == 1:   # on that device, not wherever the inputs happen to be
            out = run(*jax.device_put((thetas, data), devs[0]))
        elif any(d.platform == "cpu" for d in devs):
            with one_matrix_per_call():   # traced on the first call: the deadlock-free eigenvalues
                out = sharding.per_device(run, mesh, thetas, data)
        else:
            out = sharding.per_device(run, mesh, thetas, data)
        return sharding.first_rows(out, P)   # several devices' output is cut on the first

    return call


@dataclasses.dataclass
class PopulationResult:
    theta: dict                 # the best certified candidate (no leading axis)
    loss: float                 # its objective (inf if none was certified)
    history: list               # per generation: generation, evals, time_s, best_loss, gen_best_loss, sigma, theta
    top: list                   # the best distinct certified candidates: (loss, theta vector), best first
    evaluations: int
    generations: int
    compile_s: float
    wall_s: float
    evaluate: Callable | None = None   # the batched evaluator it ran (compiled)
    restarts: int = 0                  # restarts made (with blocks: summed over the blocks)
    blocks: int = 0                    # separate searches (a gain schedule's groups), 0: one search


class Blocks(NamedTuple):
    """A separable objective's structure: ``f(x) = sum_g weights[g] f_g(x[g-th block])``.

    A gain schedule's objective is such a sum (:class:`tuning.schedule.ScheduledProblem`: each
    distance group's loss depends on that group's parameter set only), and so is its
    certificate (every group certified). ``values(aux) -> (F, OK)``, each ``(P, G)``: the
    blocks' objectives and certificates from the batched evaluator's ``aux``.
    """

    sizes: tuple          # numbers per block, in the flat vector's order
    weights: tuple        # each block's weight in the objective
    values: Callable


class BlockCMAES:
    """One :class:`CMAES` per block of a separable objective, sampled together.

    Candidate ``i`` of a generation is the concatenation of every block's candidate ``i``, so a
    generation is still one batched evaluation, and each block's search is told its own
    block's values: ``G`` searches in ``n / G`` dimensions for the price of one, which is what
    separability buys over one search in ``n`` (CMA-ES's generations to converge grow about
    like ``n^2`` on such problems).
    """

    def __init__(self, x0, sizes, sigma0: float, popsize: int, seed: int = 0):
        x0 = np.asarray(x0, np.float64)
        self.cuts = np.cumsum((0,) + tuple(sizes))
        popsize = int(popsize or 4 + int(3 * math.log(max(sizes))))   # one population for every block
        self.parts = [CMAES(x0[i:j], sigma0, popsize, seed + 104729 * b)
                      for b, (i, j) in enumerate(zip(self.cuts[:-1], self.cuts[1:]))]
        self.n, self.lam = int(x0.size), self.parts[0].lam

    @property
    def sigma(self) -> float:
        return max(es.sigma for es in self.parts)

    def ask(self) -> np.ndarray:
        return np.concatenate([es.ask() for es in self.parts], axis=1)

    def tell(self, X: np.ndarray, F: np.ndarray) -> None:
        """``F``: ``(lambda, G)``, each block's values."""
        for b, (es, i, j) in enumerate(zip(self.parts, self.cuts[:-1], self.cuts[1:])):
            es.tell(X[:, i:j], F[:, b])



def population_search(loss: Callable, certified: Callable, theta0: dict, data, *, popsize: int, generations: int,
                      sigma0: float, seed: int, budget_s: float | None = None, patience: int = 0,
                      keep: int = 8, progress: bool = False, on_generation: Callable | None = None,
                      evaluate: Callable | None = None, explore: Callable | None = None,
                      explore_generations: int = 0, restarts: int = 0, growth: int = 2,
                      blocks: Blocks | None = None) -> PopulationResult:
    """CMA-ES from ``theta0`` (module docstring); each generation is one batched evaluation.

    ``explore(rng, n) -> (n, dim)`` draws space-filling candidates (e.g. uniform inside the
    tuning bounds); the first ``explore_generations`` generations are such draws (the start
    among them), and CMA-ES then starts at the best certified one. Stops after
    ``generations * popsize`` evaluations (``generations`` generations of the first
    population; a restart's larger generation counts as several), when ``budget_s`` of wall
    time (from the call, compile included) is
    spent, or after ``patience`` generations without a better certified candidate (0:
    never). ``keep`` best distinct certified candidates are returned for a gradient
    refinement.

    Restarts (IPOP, Auger and Hansen 2005): when a CMA-ES run has converged (:func:`converged`)
    and fewer than ``restarts`` restarts were made, a new run starts from ``theta0`` with
    ``growth`` times the population (at most :data:`MAX_POPULATION`), a new seed and ``sigma0``. A larger generation is
    evaluated in pieces of ``popsize`` candidates, so the batched evaluator compiled for the
    first never compiles again. The best certified candidate over all runs is returned.

    ``blocks`` (a separable objective, :class:`Blocks`): one search per block
    (:class:`BlockCMAES`), each started at its own block's best explored point and restarted
    on its own when its own values have converged (from ``theta0``'s block, a new seed, the
    same population: the blocks share each generation's batch); from the
    first CMA-ES generation on, candidate 0 of every generation is the concatenation of each
    block's best certified part so far (evaluated like any candidate, and left out of the
    searches' updates), so the best combination is a measured point, not an inferred one.
    """
    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    x_start = flatten(theta0)

    def make(x0, lam, s):
        if blocks is None:
            return CMAES(x0, sigma0, lam, s)
        return BlockCMAES(x0, blocks.sizes, sigma0, lam, s)

    if int(growth) != growth or growth < 1:
        raise ValueError(f"growth must be a whole number >= 1, not {growth!r}")
    growth = int(growth)
    es = make(x_start, popsize, seed)
    lam0 = es.lam
    max_lam = max(lam0, (MAX_POPULATION // lam0) * lam0)   # restarts grow up to this (a multiple of lam0)
    run = evaluate or batched_loss(loss, certified)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 23]))
    best, best_x = math.inf, x_start.copy()
    if blocks is not None:
        cuts = np.cumsum((0,) + tuple(blocks.sizes))
        part_best = [math.inf] * len(blocks.sizes)                       # each block's best certified value
        part_x = [x_start[i:j].copy() for i, j in zip(cuts[:-1], cuts[1:])]
        part_run = [[] for _ in blocks.sizes]          # each block's run-best history (its own restarts)
        part_restarts = [0] * len(blocks.sizes)
    top: list = []
    history = []
    compile_s = 0.0
    since = 0
    evals = 0
    runs = 0                   # restarts made
    run_best: list = []        # per generation of this CMA-ES run: its best finite value so far
    over = False
    max_evals = generations * lam0   # the budget: ``generations`` generations of the first population
    with tqdm(total=max_evals, desc="population", unit="eval", disable=not progress, leave=False) as bar:
        g = -1
        while evals < max_evals:
            g += 1
            exploring = g < explore_generations and explore is not None
            X = explore(rng, es.lam) if exploring else es.ask()
            if g == 0:  # the start itself is a candidate of the first generation
                X[0] = x_start
            injected = blocks is not None and not exploring and g > 0
            if injected:
                X[0] = np.concatenate(part_x)
            f, ok = np.full(len(X), np.inf), np.zeros(len(X), bool)
            F = OK = None
            for i in range(0, len(X), lam0):   # pieces of the first population: one compiled shape
                ts = time.perf_counter()
                fi, oki, auxi = run(unflatten(X[i:i + lam0], theta0), data)
                f[i:i + lam0], ok[i:i + lam0] = np.asarray(fi, np.float64), np.asarray(oki, bool)
                if blocks is not None:
                    Fi, OKi = blocks.values(auxi)
                    F = np.asarray(Fi, np.float64) if F is None else np.concatenate([F, np.asarray(Fi, np.float64)])
                    OK = np.asarray(OKi, bool) if OK is None else np.concatenate([OK, np.asarray(OKi, bool)])
                if g == 0:
                    compile_s = time.perf_counter() - ts
                spent = (budget_s is not None and time.perf_counter() - t0 >= budget_s) or evals + i + lam0 >= max_evals
                if spent and i + lam0 < len(X):
                    over = True   # out of time or evaluations inside a large generation: keep what was evaluated
                    X, f, ok = X[:i + lam0], f[:i + lam0], ok[:i + lam0]
                    break
            evals += len(X)
            good = ok & np.isfinite(f)
            if blocks is not None:
                for b in range(len(part_best)):
                    fb = np.where(OK[:, b] & np.isfinite(F[:, b]), F[:, b], np.inf)
                    i = int(np.argmin(fb))
                    if fb[i] < part_best[b]:
                        part_best[b], part_x[b] = float(fb[i]), X[i, cuts[b]:cuts[b + 1]].copy()
            if not exploring and not over:
                if blocks is None:
                    es.tell(X, np.where(np.isfinite(f), f, np.inf))
                else:
                    Ft = np.where(np.isfinite(F), F, np.inf)
                    k = int(injected)   # the injected combination is not one of the searches' samples
                    es.tell(X[k:], Ft[k:])
            improved = False
            for i in np.nonzero(good)[0][np.argsort(f[good], kind="stable")]:
                if f[i] < best:
                    best, best_x, improved = float(f[i]), X[i].copy(), True
                _insert(top, float(f[i]), X[i], keep)
            since = 0 if improved else since + 1
            gen_best = float(np.min(np.where(good, f, np.inf)))
            history.append({"generation": g, "evals": evals, "lam": len(X), "run": runs,
                            "time_s": time.perf_counter() - t0, "best_loss": best, "gen_best_loss": gen_best,
                            "sigma": es.sigma, "theta": best_x.copy()})
            if exploring and g == explore_generations - 1:  # CMA-ES from the best explored point
                es = make(best_x if blocks is None else np.concatenate(part_x), popsize, seed)
            elif over or evals >= max_evals:
                pass   # the last generation: a restart now would never run
            elif not exploring and blocks is None:
                _extend_best(run_best, f)
                if runs < restarts and converged(es, run_best):
                    runs += 1
                    es = make(x_start, min(lam0 * growth**runs, max_lam), seed + 7919 * runs)
                    run_best = []
            elif not exploring:   # each block restarts on its own (same population: the blocks share a batch)
                for b in range(len(es.parts)):
                    _extend_best(part_run[b], F[int(injected):, b])   # this run's samples, not the injected one
                    if part_restarts[b] < restarts and converged(es.parts[b], part_run[b]):
                        part_restarts[b] += 1
                        es.parts[b] = CMAES(x_start[cuts[b]:cuts[b + 1]], sigma0, lam0,
                                            seed + 7919 * part_restarts[b] + 104729 * b)
                        part_run[b] = []
                runs = sum(part_restarts)
            bar.update(len(X))
            bar.set_postfix(best=f"{best:.4g}")
            if on_generation is not None:
                on_generation(history[-1])
            if over or (budget_s is not None and time.perf_counter() - t0 >= budget_s):
                break
            if patience and since >= patience:
                break
    return PopulationResult(_first(unflatten(best_x, theta0)), best, history, top, evals,
                            len(history), compile_s, time.perf_counter() - t0, run, runs,
                            0 if blocks is None else len(blocks.sizes))


def population_blocks(prob, tuning) -> Blocks | None:
    """The blocks to search separately: a gain schedule's groups when ``tuning.population_blocks``
    is on and ``prob`` has more than one (:meth:`tuning.schedule.ScheduledProblem.blocks`), else None."""
    if not (tuning.population_blocks and hasattr(prob, "blocks")):
        return None
    blocks = prob.blocks()
    return blocks if len(blocks.sizes) > 1 else None   # one group: the plain search


def _extend_best(history: list, values) -> None:
    """Append the run's best finite value so far, given this generation's ``values``."""
    finite = np.asarray(values, np.float64)
    finite = finite[np.isfinite(finite)]
    history.append(min(history[-1] if history else math.inf, float(finite.min()) if finite.size else math.inf))


def converged(es: CMAES, run_best: list, tol: float = 1e-6) -> bool:
    """Whether a CMA-ES run has stopped making progress (Hansen's tutorial, B.3, adapted); with
    blocks, each block's run is judged on its own.

    ``run_best`` is the run's best value so far, one entry per generation. Converged when over
    the last ``es.window`` generations (``10 + ceil(30 n / lambda)``) it improved by less than
    ``tol`` (relative), or :meth:`CMAES.stuck`: the steps below 1e-8 in every direction, or the
    covariance's condition number past 1e14.
    """
    w = es.window
    if len(run_best) > w and math.isfinite(run_best[-1]):
        if run_best[-w - 1] - run_best[-1] <= tol * abs(run_best[-1]):
            return True
    return es.stuck()


def _first(theta):
    return {k: _first(v) for k, v in theta.items()} if isinstance(theta, dict) else np.asarray(theta)


def _insert(top: list, f: float, x: np.ndarray, keep: int) -> None:
    """Keep the ``keep`` best candidates that differ (no two closer than 1e-3 in theta)."""
    for j, (fj, xj) in enumerate(top):
        if np.max(np.abs(xj - x)) < 1e-3:
            if f < fj:
                top[j] = (f, x.copy())
                top.sort(key=lambda t: t[0])
            return
    top.append((f, x.copy()))
    top.sort(key=lambda t: t[0])
    del top[keep:]
