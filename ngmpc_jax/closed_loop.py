"""The one closed-loop harness: any controller of the registry against any plant, batched,
padded, sharded, checkpointed, with streaming metrics.

One scenario is a step of ``r = distance_mm`` from rest at ``start_mm`` (default 0: plant
state, controller state and ``u(-1)`` all zero) for ``loop.steps`` samples of ``loop.Ts`` s.
The linear model describes the motion about the start (``y = start + `` its response from
rest; its slowest pole, 0.9992 and not 1, would otherwise pull a rod at rest towards 0, which
the rig does not do); the physics plant starts with its rod at ``start_mm``.
At sample k::

    y(k)    = measure(plant)                   the rod position, quantised and noisy, mm
    u(k)    = controller.step(y(k), r)         PWM counts, applied over [k Ts, (k+1) Ts)
    plant   <- plant.step(u(k))                (:mod:`ngmpc_jax.plants`: the identified model
                                                with perturbations, or the physics plant)

The batch is formed once, here: ``distances_mm`` has shape ``(B,)`` and each leaf of
``params`` is either unbatched (one parameter set for all scenarios) or has a leading axis
of size ``B`` (:meth:`~ngmpc_jax.controllers.base.Controller.batched`). The controller's
design is computed inside the traced function in float64 from ``design_plant`` (the
identified model; defaults to ``plant``) and cast to ``loop.dtype``.

Metrics stream in the scan carry; ``(B, T)`` trajectories are stored only with
``loop.trajectories``. Metrics are of the rod's true position, not of the measurement.

Precision: the controller (observer, law, QP, metrics) runs in ``loop.dtype``; the plant is
always simulated in float64. The identified model's poles make
``1 - 1.869 + 0.9976 - 0.1284 = 0.0002``, so rounding ``Ap`` to float32 alone changes the
plant's velocity gain by about 1e-4 relative, and simulating it in float32 would test a
different plant (about 3e-3 mm off at 150 mm); with a float64 plant a float32 rollout agrees
with float64 to about 1e-4 mm over 2000 samples (tested).
"""

from __future__ import annotations

from . import _x64  # noqa: F401  (float64 on)

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import metrics as _m
from . import plants, sharding
from . import qp as _qp
from .loop import LoopSpec
from .perturbations import Perturbation, PerturbationStatic, encoder_inverse, nominal_perturbation, perturbed_measure

__all__ = ["RolloutResult", "rollout", "rollout_jit", "LANES", "LoopSpec"]

LANES = _qp.LANES  # the scenario axis is padded to a multiple of this per device (see rollout)


class RolloutResult(NamedTuple):
    metrics: _m.StepMetrics      # each leaf (B,)
    smooth: _m.SmoothMetrics     # each leaf (B,)
    ys: object                   # (B, T) mm, or None
    us: object                   # (B, T) PWM counts, or None


_FLOAT_FIELDS = ("gain", "gain_extend", "gain_retract", "deadzone_extend", "deadzone_retract", "stiction",
                 "coulomb", "encoder_mm", "noise_std_mm")


def _cast(tree, dtype):
    return jax.tree.map(lambda x: jnp.asarray(x).astype(dtype), tree)


def _single(params, r, y0, plant, pert: Perturbation, design_plant, *, loop: LoopSpec, pstatic: PerturbationStatic):
    ctrl, static = loop.controller, loop.static
    dtype = jnp.dtype(loop.dtype)
    steps, Ts = loop.steps, loop.Ts
    design = _cast(ctrl.design(params, static, design_plant, Ts), dtype)
    p = _cast(params, dtype)
    pdt = jnp.dtype(jnp.float64)  # the plant is always simulated in float64 (module docstring)
    pl = plants.prepare(plant)
    pert = pert._replace(**{f: jnp.asarray(getattr(pert, f)).astype(pdt) for f in _FLOAT_FIELDS})
    y0 = jnp.asarray(y0, dtype)
    inv_q = encoder_inverse(pert.encoder_mm)  # once per scenario, not per sample

    def segment(carry, k0: int, k1: int, r, y_from, remat: int = 0):
        """Samples ``k0 .. k1 - 1`` towards ``r``, scored as the move from ``y_from``: ``y`` and
        ``r`` measured from there, times the move's sign, so a retract move is scored like an
        extending one (docs/architecture.md)."""
        n = k1 - k0
        sgn = jnp.where(r >= y_from, 1.0, -1.0).astype(dtype)
        r_n = sgn * (r - y_from)
        ss = _m.ss_window_samples(Ts, n)

        def body(c, k):
            xp, cs, mc = c
            y_rod = plants.output(pl, xp)
            y = perturbed_measure(pert, pstatic, y_rod, k, inv_q).astype(dtype)
            cs, out = ctrl.step(design, p, static, cs, y, r)
            xp = plants.step(pl, pert, pstatic, xp, out.u.astype(pdt))
            y_true = y_rod.astype(dtype)
            mc = _m.metrics_update(mc, sgn * (y_true - y_from), out.u, out.du, r_n, Ts=Ts, band=loop.band, steps=n,
                                   ss_samples=ss, smooth=loop.smooth)
            return (xp, cs, mc), ((y_true, out.u) if loop.trajectories else None)

        init = carry + (_m.metrics_init(dtype),)
        ks = jnp.arange(k0, k1, dtype=jnp.int32)
        if remat and not loop.trajectories and n % remat == 0 and n > remat:
            # Checkpointed blocks of `remat` samples: reverse mode stores one carry per block and
            # recomputes each block's residuals during the backward pass (memory O(steps / remat)).
            block = jax.checkpoint(lambda c, kb: (jax.lax.scan(body, c, kb)[0], None))
            (xp, cs, mc), _ = jax.lax.scan(block, init, ks.reshape(n // remat, remat))
            traj = None
        else:
            (xp, cs, mc), traj = jax.lax.scan(body, init, ks)
        exact, smooth = _m.metrics_finalize(mc, r_n, Ts=Ts, steps=n, ss_samples=ss, smooth=loop.smooth)
        return (xp, cs), exact, smooth, traj

    carry = (plants.init(pl, pstatic, y0.astype(pdt)), ctrl.init(design, static, dtype, y0))
    if not loop.profile:
        _, exact, smooth, traj = segment(carry, 0, steps, jnp.asarray(r, dtype), y0, loop.remat)
        ys, us = traj if loop.trajectories else (None, None)
        return RolloutResult(exact, smooth, ys, us)
    # A reference profile: one experiment of steps to r_j from sample k_j on, each scored as the
    # move from the reference before it (from the start for the first); metrics (S,) per scenario.
    bounds = [k for k, _ in loop.profile] + [steps]
    y_from, parts = y0, []
    for j, (k0, rj) in enumerate(loop.profile):
        rj = jnp.asarray(rj, dtype)
        carry, exact, smooth, traj = segment(carry, k0, bounds[j + 1], rj, y_from)
        parts.append((exact, smooth, traj))
        y_from = rj
    stack = lambda trees: jax.tree.map(lambda *x: jnp.stack(x), *trees)  # noqa: E731
    exact, smooth = stack([e for e, _, _ in parts]), stack([s for _, s, _ in parts])
    ys = us = None
    if loop.trajectories:
        ys = jnp.concatenate([t[0] for _, _, t in parts])
        us = jnp.concatenate([t[1] for _, _, t in parts])
    return RolloutResult(exact, smooth, ys, us)


def rollout(loop: LoopSpec, params, distances_mm, plant, design_plant=None, *,
            perturbation: Perturbation | None = None, perturbation_static: PerturbationStatic | None = None,
            devices=None, start_mm=None) -> RolloutResult:
    """Run ``B = len(distances_mm)`` closed-loop step responses of ``loop``. See the module docstring.

    ``distances_mm`` are the references ``r`` (mm, absolute); ``start_mm`` (scalar or ``(B,)``;
    default 0, or the physics plant's ``x0``) the positions the rod, the observer and the controller start at, at rest with
    ``u(-1) = 0`` (bumpless: :func:`ngmpc_jax.controller.controller_init`). A reference below
    its start is a retract move; the metrics are of the move ``r - start`` in its own direction.

    ``devices`` (default: all of ``jax.devices()``, or the default device alone for a batch
    under :data:`MIN_SHARD` scenarios a device in a one-process run) share the scenario axis;
    the numbers do not depend on how many there are. In a multi-process run (:mod:`ngmpc_jax.distributed`)
    every process calls this with the same arguments and gets the whole result, gathered from
    every process's devices (arrays on its own first device, safe to convert to NumPy). In one
    process the result is sharded over the devices where the batch splits into their equal,
    whole-vector shares (:func:`padding` adds none), and otherwise on the first device (the one
    device, with one device): results of two sizes may sit on different devices, so convert
    them (``np.asarray``) or ``jax.device_put`` them before arithmetic between them.

    ``plant`` may carry a leading batch axis (one plant per scenario, e.g. with displaced
    poles), or be a :class:`~ngmpc_jax.physics.PhysicsPlant` (scalar or ``(B,)`` leaves;
    ``design_plant``, the identified model, is then required); ``perturbation`` (each leaf
    ``(B,)``, see :mod:`ngmpc_jax.perturbations`) with ``perturbation_static`` perturbs the
    plant step.

    Inputs are canonicalised to float64 arrays here, so that Python floats, NumPy scalars
    and JAX arrays all hit the same compiled program; the compiled entry point is
    :data:`rollout_jit`.
    """
    f64 = jnp.float64
    params = _cast(params, f64)
    distances_mm = jnp.atleast_1d(jnp.asarray(distances_mm, f64))
    B = distances_mm.shape[0]
    if start_mm is None:  # the physics plant's own initial position, else 0
        start_mm = jnp.asarray(plant.x0, f64) * 1e3 if plants.is_physics(plant) else 0.0
    start_mm = jnp.broadcast_to(jnp.asarray(start_mm, f64), (B,))
    plant, design_plant = plants.canonical(plant, design_plant, B)
    if perturbation is None:
        nom = nominal_perturbation()
        perturbation = jax.tree.map(lambda x: jnp.broadcast_to(x, (B,) + x.shape), nom)
        perturbation_static = PerturbationStatic()
    elif perturbation_static is None:
        raise ValueError("perturbation_static is required with perturbation")
    n_dev = len(jax.devices()) if devices is None else len(devices)
    small = devices is None and B < MIN_SHARD * n_dev and jax.process_count() == 1
    local = n_dev == 1 or small or _is_tracer(distances_mm, params)
    n_pad = padding(B, 1 if local else n_dev)
    batched = {"distances": distances_mm, "start": start_mm, "perturbation": perturbation}
    shared = {"design_plant": design_plant}
    (batched if loop.controller.batched(params) else shared)["params"] = params
    (batched if plants.batch_axis(plant) == 0 else shared)["plant"] = plant
    batched = sharding.pad_batch(batched, n_pad)
    run = functools.partial(rollout_jit, loop=loop, pstatic=perturbation_static)
    if local:
        args = {**batched, **shared}
        if devices is not None and n_dev == 1 and not _is_tracer(distances_mm, params):
            args = jax.device_put(args, devices[0])   # on the device asked for, not the default one
        out = run(*(args[k] for k in _ARGS))
    else:
        mesh = sharding.batch_mesh(devices)
        out = sharding.per_device(lambda b, s: run(*({**b, **s}[k] for k in _ARGS)), mesh, batched, shared)
    if not local and sharding.spans_processes(mesh):  # several processes: every one gets every scenario
        out = sharding.gather(out, mesh)
    out = sharding.first_rows(out, B) if n_pad else out   # a sharded result is cut on the first device
    if loop.profile:  # (B, S) metrics of the profile's steps, as (B * S,) rows: scenario-major, like distances
        flat = lambda t: jax.tree.map(lambda x: x.reshape(-1), t)  # noqa: E731
        out = out._replace(metrics=flat(out.metrics), smooth=flat(out.smooth))
    return out


_ARGS = ("params", "distances", "plant", "perturbation", "design_plant", "start")
""":data:`rollout_jit`'s arguments in order, as :func:`rollout` names them."""


MIN_SHARD = 64
"""Scenarios a device below which a default rollout stays on one device: sharding three step
responses over two host devices made ``ngmpc simulate`` 1.3 s slower (6.05 s against 4.79 s,
2026-12-23), for no gain."""


def padding(B: int, n_dev: int = 1) -> int:
    """Copies of the last scenario to append so that each device's share is a multiple of
    :data:`LANES` and not a multiple of 512 (cut off after the run; the numbers do not change).

    Measured with ``benchmarks/gradient.py`` on this project's CPU: XLA vectorises the
    batched loop body fully only for whole vectors (a reverse-mode gradient over 4095
    scenarios took 2.1 s, over 4098 0.91 s), and per-device shares that are multiples of 512
    (arrays of 4 KB multiples) put every loop-state array in the same cache sets: an
    objective over 4096 scenarios took 0.285 s, over 4104 0.21 s.
    """
    per = -(-B // n_dev)
    per += (-per) % LANES
    if per % 512 == 0:
        per += LANES
    return per * n_dev - B


def _is_tracer(*trees) -> bool:
    """Inside someone else's trace (grad, jit, vmap), leave placement to the caller."""
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(trees))


@functools.partial(jax.jit, static_argnames=("loop", "pstatic"))
def rollout_jit(params, distances_mm, plant, perturbation: Perturbation, design_plant, start_mm, *, loop: LoopSpec,
                pstatic: PerturbationStatic) -> RolloutResult:
    """The jitted core of :func:`rollout` (call that instead; it canonicalises inputs)."""
    p_axis = 0 if loop.controller.batched(params) else None
    fn = functools.partial(_single, design_plant=design_plant, loop=loop, pstatic=pstatic)
    return jax.vmap(fn, in_axes=(p_axis, 0, 0, plants.batch_axis(plant), 0))(params, distances_mm, start_mm, plant,
                                                                             perturbation)
