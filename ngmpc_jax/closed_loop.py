"""The closed loop of plant, observer and NG-CMPC, run by ``jax.lax.scan``, batched and jitted.

One scenario is a step of ``r = distance_mm`` from rest (plant state, observer
state and ``u(-1)`` all zero) for ``steps`` samples of ``Ts`` s. At sample k
(see :mod:`ngmpc_jax.controller` for the controller's part):

    y(k)    = Cp xp(k)                         measured, mm
    u(k)    = controller(y(k), r)              PWM counts, applied over [k Ts, (k+1) Ts)
    xp(k+1) = Ap xp(k) + Bp u(k)               (simulated in the incremental realisation
                                                of :class:`ngmpc_jax.model.PlantState`)

The batch is formed once, here: ``distances_mm`` has shape ``(B,)`` and each
leaf of ``params`` is either unbatched (one parameter set for all scenarios)
or has a leading axis of size ``B``. The design (Omega, Psi, K_mpc, K_obs) is
computed inside the traced function in float64 from ``design_plant`` (the
nominal model; defaults to ``plant``) and cast to the rollout ``dtype``.

Metrics stream in the scan carry; ``(B, T)`` trajectories are stored only with
``trajectories=True``.

Precision: the controller (observer, law, QP, metrics) runs in the rollout
``dtype``; the plant is always simulated in float64. The identified model's
poles make ``1 - 1.869 + 0.9976 - 0.1284 = 0.0002``, so rounding ``Ap`` to
float32 alone changes the plant's velocity gain by about 1e-4 relative, and
simulating it in float32 would test a different plant (about 3e-3 mm off at
150 mm); with a float64 plant a float32 rollout agrees with float64 to about
1e-4 mm over 2000 samples (tested).
"""

from __future__ import annotations

from . import _x64  # noqa: F401  (float64 on)

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import metrics as _m
from . import sharding
from .controller import controller_init, controller_step
from .design import Params, Static, make_design
from . import plants
from .model import Plant
from .perturbations import Perturbation, PerturbationStatic, encoder_inverse, nominal_perturbation, perturbed_measure

__all__ = ["RolloutResult", "rollout", "rollout_jit", "params_batched", "LANES"]

LANES = 8  # the scenario axis is padded to a multiple of this per device (see rollout)


class RolloutResult(NamedTuple):
    metrics: _m.StepMetrics      # each leaf (B,)
    smooth: _m.SmoothMetrics     # each leaf (B,)
    ys: object                   # (B, T) mm, or None
    us: object                   # (B, T) PWM counts, or None


_FLOAT_FIELDS = ("gain", "gain_extend", "gain_retract", "deadzone_extend", "deadzone_retract", "stiction",
                 "coulomb", "encoder_mm", "noise_std_mm")


def params_batched(params: Params) -> bool:
    """True if ``params`` carries a leading batch axis."""
    return jnp.ndim(params.k) == 1


def _cast(tree, dtype):
    return jax.tree.map(lambda x: jnp.asarray(x).astype(dtype), tree)


def _single(params: Params, r, plant: Plant, pert: Perturbation, design_plant: Plant, *, static: Static,
            steps: int, Ts: float, band: float, dtype, trajectories: bool, pstatic: PerturbationStatic,
            smooth: bool, remat: int):
    design = _cast(make_design(design_plant, params, static), dtype)
    p = _cast(params, dtype)
    pdt = jnp.dtype(jnp.float64)  # the plant is always simulated in float64 (module docstring)
    pl = plants.prepare(plant)
    pert = pert._replace(**{f: jnp.asarray(getattr(pert, f)).astype(pdt) for f in _FLOAT_FIELDS})
    r = jnp.asarray(r, dtype)
    n_aug = len(design_plant.Ap) + 1
    ss = _m.ss_window_samples(Ts, steps)
    inv_q = encoder_inverse(pert.encoder_mm)  # once per scenario, not per sample

    def body(carry, k):
        xp, cs, mc = carry
        y_rod = plants.output(pl, xp)
        y = perturbed_measure(pert, pstatic, y_rod, k, inv_q).astype(dtype)
        cs, out = controller_step(design, p, static, cs, y, r)
        u, du = out.u, out.du
        xp = plants.step(pl, pert, pstatic, xp, u.astype(pdt))
        # Metrics are of the rod's true position, not of the noisy measurement.
        y_true = y_rod.astype(dtype)
        mc = _m.metrics_update(mc, y_true, u, du, r, Ts=Ts, band=band, steps=steps, ss_samples=ss, smooth=smooth)
        return (xp, cs, mc), ((y_true, u) if trajectories else None)

    init = (plants.init(pl, pstatic), controller_init(n_aug, dtype), _m.metrics_init(dtype))
    ks = jnp.arange(steps, dtype=jnp.int32)
    if remat and not trajectories and steps % remat == 0 and steps > remat:
        # Checkpointed blocks of `remat` samples: reverse mode stores one carry per block and
        # recomputes each block's residuals during the backward pass (memory O(steps / remat)).
        block = jax.checkpoint(lambda c, kb: (jax.lax.scan(body, c, kb)[0], None))
        (_, _, mc), _ = jax.lax.scan(block, init, ks.reshape(steps // remat, remat))
        traj = None
    else:
        (_, _, mc), traj = jax.lax.scan(body, init, ks)
    exact, smooth = _m.metrics_finalize(mc, r, Ts=Ts, steps=steps, ss_samples=ss)
    ys, us = traj if trajectories else (None, None)
    return RolloutResult(exact, smooth, ys, us)


def rollout(params: Params, distances_mm, plant: Plant, design_plant: Plant | None = None, *,
            static: Static, steps: int, Ts: float, band: float = 0.02,
            dtype: str = "float64", trajectories: bool = False, devices=None,
            perturbation: Perturbation | None = None,
            perturbation_static: PerturbationStatic | None = None, smooth: bool = True,
            remat: int = 0) -> RolloutResult:
    """Run ``B = len(distances_mm)`` closed-loop step responses. See the module docstring.

    ``devices`` (default: all of ``jax.devices()``) share the scenario axis;
    the numbers do not depend on how many there are.

    ``plant`` may carry a leading batch axis (one plant per scenario, e.g. with
    displaced poles), or be a :class:`~ngmpc_jax.physics.PhysicsPlant` (scalar or ``(B,)``
    leaves; ``design_plant``, the identified model, is then required); ``perturbation`` (each leaf ``(B,)``, see
    :mod:`ngmpc_jax.perturbations`) with ``perturbation_static`` perturbs the plant
    step. Metrics are computed on the rod's true position. ``smooth=False`` skips the
    smooth surrogates (left at zero), which cost transcendentals per sample.
    ``remat = K > 0`` (dividing ``steps``) checkpoints the scan in blocks of ``K`` samples,
    so that reverse-mode gradients store one loop state per block instead of every
    sample's residuals (same numbers; see ``benchmarks/gradient.py``).

    Inputs are canonicalised to float64 arrays here, so that Python floats,
    NumPy scalars and JAX arrays all hit the same compiled program; the
    compiled entry point is :data:`rollout_jit`.
    """
    f64 = jnp.float64
    params = _cast(Params(*params), f64)
    distances_mm = jnp.atleast_1d(jnp.asarray(distances_mm, f64))
    B = distances_mm.shape[0]
    plant, design_plant = plants.canonical(plant, design_plant, B)
    if perturbation is None:
        nom = nominal_perturbation()
        perturbation = jax.tree.map(lambda x: jnp.broadcast_to(x, (B,) + x.shape), nom)
        perturbation_static = PerturbationStatic()
    elif perturbation_static is None:
        raise ValueError("perturbation_static is required with perturbation")
    run = functools.partial(rollout_jit, static=static, steps=int(steps), Ts=float(Ts), band=float(band),
                            dtype=str(jnp.dtype(dtype)), trajectories=bool(trajectories),
                            pstatic=perturbation_static, smooth=bool(smooth), remat=int(remat))
    n_dev = len(jax.devices()) if devices is None else len(devices)
    local = n_dev == 1 or _is_tracer(distances_mm, params)
    n_pad = padding(B, 1 if local else n_dev)
    batched = {"distances": distances_mm, "perturbation": perturbation}
    shared = {"design_plant": design_plant}
    (batched if params_batched(params) else shared)["params"] = params
    (batched if plants.batch_axis(plant) == 0 else shared)["plant"] = plant
    batched = sharding.pad_batch(batched, n_pad)
    if local:
        args = {**batched, **shared}
    else:
        mesh = sharding.batch_mesh(devices)
        args = {**sharding.shard_batch(batched, mesh), **sharding.replicate(shared, mesh)}
    out = run(args["params"], args["distances"], args["plant"], args["perturbation"], args["design_plant"])
    return jax.tree.map(lambda x: x[:B], out) if n_pad else out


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


@functools.partial(jax.jit, static_argnames=("static", "steps", "Ts", "band", "dtype", "trajectories", "pstatic",
                                             "smooth", "remat"))
def rollout_jit(params: Params, distances_mm, plant: Plant, perturbation: Perturbation, design_plant: Plant, *,
                static: Static, steps: int, Ts: float, band: float,
                dtype: str, trajectories: bool, pstatic: PerturbationStatic, smooth: bool,
                remat: int = 0) -> RolloutResult:
    """The jitted core of :func:`rollout` (call that instead; it canonicalises inputs)."""
    p_axis = 0 if params_batched(params) else None
    plant_axis = plants.batch_axis(plant)
    fn = functools.partial(_single, design_plant=design_plant, static=static,
                           steps=steps, Ts=Ts, band=band, dtype=jnp.dtype(dtype),
                           trajectories=trajectories, pstatic=pstatic, smooth=smooth, remat=remat)
    return jax.vmap(fn, in_axes=(p_axis, 0, plant_axis, 0))(params, distances_mm, plant, perturbation)
