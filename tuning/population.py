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

:func:`hybrid` runs the population search first and refines its best distinct certified
candidates with the gradient tuner (:func:`tuning.tuner.optimise`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["CMAES", "PopulationResult", "population_search", "flatten", "unflatten", "batched_loss",
           "uniform_explorer"]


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

    def ask(self) -> np.ndarray:
        """``(lambda, n)`` candidates."""
        z = self.rng.standard_normal((self.lam, self.n))
        return self.mean + self.sigma * (z * self.D) @ self.B.T

    def tell(self, X: np.ndarray, f: np.ndarray) -> None:
        """Update from the candidates ``X`` and their values ``f`` (lower is better; non-finite last)."""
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


CHUNK = 4   # candidates per vectorised piece of a generation (module of batched_loss)


def batched_loss(loss: Callable, certified: Callable, devices=None, chunk: int = CHUNK) -> Callable:
    """``(thetas, data) -> (losses (P,), certified (P,), aux)``: one jitted call for ``P`` candidates.

    The candidates are spread over ``devices`` (default: every device): each device runs its
    share, the data (the scenario batch) is copied to each once. On this project's 2-core CPU
    with two host devices a generation of 24 takes half the time it takes on one.

    The same numbers on any number of devices: XLA's CPU code gives a candidate's objective
    bits that depend on how many candidates one vectorised call holds (24 at once against 12 at
    once differed by 1.9e-12, paper.toml). So every device evaluates its share as a loop
    (``lax.map``) over pieces of ``chunk`` candidates, ``vmap`` inside each, and a generation is
    padded with copies of its last candidate to a whole number of pieces per device (cut off
    afterwards): the pieces, and so the numbers, do not depend on the device count.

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
    if len(devs) == 1:
        run = jax.jit(local)
    else:
        spec = jax.sharding.PartitionSpec("batch")
        run = jax.jit(jax.shard_map(local, mesh=mesh, in_specs=(spec, jax.sharding.PartitionSpec()), out_specs=spec,
                                    check_vma=False))
    placed = {}

    def call(thetas, data):
        P = int(np.shape(jax.tree.leaves(thetas)[0])[0])
        per = -(-P // len(devs))
        per = -(-per // chunk) * chunk
        thetas = sharding.pad_batch(thetas, per * len(devs) - P)
        if len(devs) > 1:
            key = id(data)
            if key not in placed:   # the batch, replicated once per data object
                placed.clear()
                placed[key] = sharding.replicate(data, mesh)
            thetas, data = sharding.shard_batch(thetas, mesh), placed[key]
        if len(devs) > 1 and any(d.platform == "cpu" for d in devs):
            with one_matrix_per_call():   # traced on the first call: the deadlock-free eigenvalues
                out = run(thetas, data)
        else:
            out = run(thetas, data)
        return jax.tree.map(lambda a: a[:P], out)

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


def population_search(loss: Callable, certified: Callable, theta0: dict, data, *, popsize: int, generations: int,
                      sigma0: float, seed: int, budget_s: float | None = None, patience: int = 0,
                      keep: int = 8, progress: bool = False, on_generation: Callable | None = None,
                      evaluate: Callable | None = None, explore: Callable | None = None,
                      explore_generations: int = 0) -> PopulationResult:
    """CMA-ES from ``theta0`` (module docstring); each generation is one batched evaluation.

    ``explore(rng, n) -> (n, dim)`` draws space-filling candidates (e.g. uniform inside the
    tuning bounds); the first ``explore_generations`` generations are such draws (the start
    among them), and CMA-ES then starts at the best certified one. Stops after
    ``generations``, when ``budget_s`` of wall time (from the call, compile included) is
    spent, or after ``patience`` generations without a better certified candidate (0:
    never). ``keep`` best distinct certified candidates are returned for a gradient
    refinement.
    """
    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    es = CMAES(flatten(theta0), sigma0, popsize, seed)
    run = evaluate or batched_loss(loss, certified)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 23]))
    best, best_x = math.inf, flatten(theta0)
    top: list = []
    history = []
    compile_s = 0.0
    since = 0
    with tqdm(total=generations, desc="population", unit="gen", disable=not progress, leave=False) as bar:
        for g in range(generations):
            exploring = g < explore_generations and explore is not None
            X = explore(rng, es.lam) if exploring else es.ask()
            if g == 0:  # the start itself is a candidate of the first generation
                X[0] = flatten(theta0)
            ts = time.perf_counter()
            f, ok, _ = run(unflatten(X, theta0), data)
            f, ok = np.asarray(f, np.float64), np.asarray(ok, bool)
            if g == 0:
                compile_s = time.perf_counter() - ts
            good = ok & np.isfinite(f)
            if not exploring:
                es.tell(X, np.where(np.isfinite(f), f, np.inf))
            improved = False
            for i in np.nonzero(good)[0][np.argsort(f[good], kind="stable")]:
                if f[i] < best:
                    best, best_x, improved = float(f[i]), X[i].copy(), True
                _insert(top, float(f[i]), X[i], keep)
            since = 0 if improved else since + 1
            if exploring and g == explore_generations - 1:  # CMA-ES from the best explored point
                es = CMAES(best_x, sigma0, popsize, seed)
            gen_best = float(np.min(np.where(good, f, np.inf)))
            history.append({"generation": g, "evals": es.lam * (g + 1), "time_s": time.perf_counter() - t0,
                            "best_loss": best, "gen_best_loss": gen_best, "sigma": es.sigma, "theta": best_x.copy()})
            bar.update(1)
            bar.set_postfix(best=f"{best:.4g}")
            if on_generation is not None:
                on_generation(history[-1])
            if budget_s is not None and time.perf_counter() - t0 >= budget_s:
                break
            if patience and since >= patience:
                break
    return PopulationResult(_first(unflatten(best_x, theta0)), best, history, top, es.lam * len(history),
                            len(history), compile_s, time.perf_counter() - t0, run)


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
