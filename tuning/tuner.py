"""Gradient tuning with optax through the differentiable closed loop.

``make_step`` is one pure step (objective, gradient, optax update) for one restart,
``vmap``-ed over restarts and jitted once. :func:`optimise` drives it from Python,
keeps each restart's best *certified* iterate (lowest objective among iterates whose
nominal spectral radius and ``k_nl(e_max)`` meet the margins, see
:mod:`tuning.objective`) and stops early when every restart has plateaued: no
relative improvement of its best objective by ``rel_tol`` in ``patience`` steps.

Gradient mode. The parameter vector is small (``k, e_max, R, alpha`` and 4 poles: 8
numbers) and the loop long (2000 samples x hundreds of scenarios). Forward mode
(``jax.jacfwd``: 8 tangents carried through the scan) needs no ``(T, B)`` tape;
reverse mode (``jax.value_and_grad``) stores the scan's residuals and runs the loop
backwards once. Measured on the paper's problem (``benchmarks/tuning.py``: 99 scenarios,
4 restarts), reverse mode costs 4.4x a plain objective evaluation and forward mode with 8
tangents 10.5x,
so ``tuning.gradient = "auto"`` uses reverse mode, and forward mode only for up to
``_FORWARD_MAX_PARAMS`` tuned numbers. The scan is checkpointed in blocks of
``tuning.checkpoint_every`` samples (:func:`ngmpc_jax.closed_loop.rollout`), which made
reverse mode both faster and 3x leaner in memory.
"""

from __future__ import annotations

import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ngmpc_jax.config import TuningConfig, view

__all__ = ["OptimiserSettings", "TuneResult", "make_optimizer", "make_step", "optimise", "gradient_mode",
           "n_numbers"]

_FORWARD_MAX_PARAMS = 2


# The optimiser's fields of the config's TuningConfig (its defaults, rules and meanings; no copies);
# OptimiserSettings.from_config(cfg.tuning) picks them from a validated config.
OptimiserSettings = view("OptimiserSettings", TuningConfig, (
    "optimizer", "learning_rate", "schedule", "steps", "clip_norm", "restarts", "restart_spread", "patience",
    "rel_tol", "gradient"), module=__name__, doc="How the tuner optimises (a view of TuningConfig).")


def make_optimizer(s: OptimiserSettings) -> optax.GradientTransformation:
    """Clipped Adam (or SGD) with the configured schedule."""
    if s.schedule == "constant":
        lr = s.learning_rate
    elif s.schedule == "cosine":
        lr = optax.cosine_decay_schedule(s.learning_rate, max(1, s.steps), alpha=0.05)
    elif s.schedule == "exponential":
        lr = optax.exponential_decay(s.learning_rate, transition_steps=max(1, s.steps), decay_rate=0.05)
    else:
        raise ValueError(f"tuning.schedule must be constant, cosine or exponential, got {s.schedule!r}")
    base = {"adam": optax.adam, "sgd": optax.sgd}[s.optimizer](lr)
    return optax.chain(optax.clip_by_global_norm(s.clip_norm), base)


def n_numbers(theta) -> int:
    """How many real numbers a (single-restart) ``theta`` holds."""
    return int(sum(np.size(x) for x in jax.tree.leaves(theta)))


def gradient_mode(setting: str, n: int) -> str:
    if setting == "auto":
        return "forward" if n <= _FORWARD_MAX_PARAMS else "reverse"
    return setting


def value_and_grad(loss_fn: Callable, mode: str) -> Callable:
    """``theta -> ((loss, aux), grad)`` in forward or reverse mode."""
    if mode == "reverse":
        return jax.value_and_grad(loss_fn, has_aux=True)
    if mode != "forward":
        raise ValueError(f"gradient mode must be forward or reverse, got {mode!r}")

    def fwd(theta):
        def f(t):
            loss, aux = loss_fn(t)
            return loss, (loss, aux)

        g, (loss, aux) = jax.jacfwd(f, has_aux=True)(theta)
        return (loss, aux), g

    return fwd


def make_step(loss_fn: Callable, optimizer: optax.GradientTransformation, mode: str,
              certified: Callable) -> Callable:
    """One pure tuner step for a batch of restarts (leading axis of ``theta``), jitted once.

    ``loss_fn(theta, data) -> (loss, aux)`` for one restart (``data``: the scenario arrays,
    shared by all restarts); ``certified(aux) -> bool``. Returns
    ``step(theta, opt_state, data) -> (theta_next, opt_state, loss, aux, ok, grad)`` where
    ``loss``, ``aux``, ``ok`` and ``grad`` belong to the input ``theta``.
    """

    def one(theta, opt_state, data):
        (loss, aux), g = value_and_grad(lambda t: loss_fn(t, data), mode)(theta)
        g = jax.tree.map(lambda x: jnp.where(jnp.isfinite(x), x, 0.0), g)
        updates, opt_state = optimizer.update(g, opt_state, theta)
        return optax.apply_updates(theta, updates), opt_state, loss, aux, certified(aux), g

    return jax.jit(jax.vmap(one, in_axes=(0, 0, None)))


class TuneResult(NamedTuple):
    theta: dict              # best certified iterate over all restarts (single restart, no leading axis)
    loss: float              # its objective
    restart: int             # which restart it came from
    step: int                # at which step
    history: list            # per step: {"step", "loss" (R,), "theta" (R, ...), "ok" (R,), "aux"}
    best_loss: np.ndarray    # (R,) best certified objective per restart (inf if none)
    stopped_early: bool
    steps_run: int
    compile_s: float
    wall_s: float
    mode: str


def _take(tree, i):
    return jax.tree.map(lambda x: np.asarray(x)[i], tree)


def optimise(loss_fn: Callable, theta0: dict, data, s: OptimiserSettings, *, certified: Callable,
             progress: bool = True, on_step: Callable | None = None, deadline: float | None = None) -> TuneResult:
    """Run the tuner from ``theta0`` (each leaf with a leading restart axis ``R``) on ``data``.

    ``deadline`` (a ``time.perf_counter()`` value) stops it after the step that passes it.
    """
    # optax mixes its int32 step count with Python floats; keep standard promotion for it
    # even when the caller runs JAX with strict promotion (as the tests do).
    with jax.numpy_dtype_promotion("standard"):
        return _optimise(loss_fn, theta0, data, s, certified=certified, progress=progress, on_step=on_step,
                         deadline=deadline)


def _optimise(loss_fn, theta0, data, s, *, certified, progress, on_step, deadline) -> TuneResult:
    import sys

    from tqdm.auto import tqdm

    n = n_numbers(_take(theta0, 0))
    mode = gradient_mode(s.gradient, n)
    opt = make_optimizer(s)
    step = make_step(loss_fn, opt, mode, certified)
    theta = jax.tree.map(jnp.asarray, theta0)
    state = jax.vmap(opt.init)(theta)
    R = int(np.shape(jax.tree.leaves(theta)[0])[0])
    best = np.full(R, np.inf)
    best_theta = jax.tree.map(np.asarray, theta)
    best_step = np.full(R, -1)
    since = np.zeros(R, int)
    history = []
    t0 = time.perf_counter()
    compile_s = 0.0
    stopped = False
    k = 0
    with tqdm(total=s.steps, desc="tune", unit="step", disable=not progress, leave=False) as bar:
        for k in range(s.steps):
            ts = time.perf_counter()
            new_theta, state, loss, aux, ok, _ = step(theta, state, data)
            loss = np.asarray(loss, np.float64)
            ok = np.asarray(ok, bool)
            if k == 0:
                compile_s = time.perf_counter() - ts
            cur = jax.tree.map(np.asarray, theta)
            history.append({"step": k, "loss": loss, "theta": cur, "ok": ok, "aux": jax.tree.map(np.asarray, aux)})
            better = ok & np.isfinite(loss) & (loss < best)
            improved = better & (loss < best - s.rel_tol * np.abs(np.where(np.isfinite(best), best, loss)))
            since = np.where(improved, 0, since + 1)
            for i in np.nonzero(better)[0]:
                best[i] = loss[i]
                best_step[i] = k
                best_theta = jax.tree.map(lambda b, c, i=i: _set(b, i, c[i]), best_theta, cur)
            theta = new_theta
            bar.update(1)
            bar.set_postfix(loss=f"{np.nanmin(loss):.4g}", best=f"{np.min(best):.4g}")
            if on_step is not None:
                on_step(history[-1])
            if k + 1 >= s.patience and np.all(since >= s.patience):
                stopped = True
                if progress:
                    tqdm.write(f"tune: {early_stop_text(k + 1, s)}", file=sys.stderr)
                break
            if deadline is not None and time.perf_counter() >= deadline:
                break
    i = int(np.argmin(best))
    return TuneResult(theta=_take(best_theta, i), loss=float(best[i]), restart=i, step=int(best_step[i]),
                      history=history, best_loss=best, stopped_early=stopped, steps_run=k + 1,
                      compile_s=compile_s, wall_s=time.perf_counter() - t0, mode=mode)


def early_stop_text(steps_run: int, s) -> str:
    """Why the tuner stopped before ``s.steps``, in words."""
    return (f"stopped early after {steps_run} of {s.steps} steps: no restart improved its best certified objective "
            f"by {s.rel_tol:g} (relative) in the last {s.patience} steps (tuning.patience, tuning.rel_tol)")


def _set(arr, i, value):
    arr = np.array(arr, copy=True)
    arr[i] = value
    return arr


def restart_starts(theta: dict, restarts: int, spread: float, seed: int) -> dict:
    """Restart 0 at ``theta``; the others at ``theta + N(0, spread^2)`` (from ``seed``)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 7]))
    out = {}
    for name, x in theta.items():
        x = np.asarray(x, np.float64)
        noise = rng.normal(0.0, spread, (restarts,) + x.shape)
        noise[0] = 0.0
        out[name] = jnp.asarray(x[None] + noise)
    return out


