"""Spreading a scenario batch over all devices with JAX's own sharding.

The rollout is elementwise across scenarios, so sharding the leading (batch) axis over a
one-dimensional mesh of every device needs no communication: each device runs its slice of the
scan, under ``shard_map`` (:func:`ngmpc_jax.closed_loop.rollout`), so that a loop over "any
scenario still working" asks only the device's own scenarios. The caller says which inputs are
batched: a shape cannot tell (a 3 x 3 plant matrix looks batched in a batch of 3). A batch that
does not divide by the device count is padded with copies of its last scenario and the padding
is cut off afterwards, so results do not depend on the device count.

On a CPU host, ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` (set
before JAX is imported) makes N host devices, one per core. Several processes
(hosts) run the same program after ``jax.distributed.initialize()``
(:mod:`ngmpc_jax.distributed`): the mesh then holds every process's devices, each
process computes its devices' slices, and :func:`gather` gives every process the
whole result before anything converts it to NumPy.
"""

from __future__ import annotations

from . import _x64  # noqa: F401  (float64 on)

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

__all__ = ["batch_mesh", "pad_batch", "shard_batch", "replicate", "spans_processes", "gather"]


def batch_mesh(devices=None) -> Mesh:
    """A 1-D mesh named ``"batch"`` over ``devices`` (default: all devices)."""
    devs = np.asarray(jax.devices() if devices is None else devices)
    return Mesh(devs.reshape(-1), ("batch",))


def pad_batch(tree, n_pad: int):
    """Pad every leaf of ``tree`` (all batched along axis 0) with ``n_pad`` copies of its last row."""
    if n_pad == 0:
        return tree
    return jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], n_pad, axis=0)], axis=0), tree)


def shard_batch(tree, mesh: Mesh):
    """Place every leaf of ``tree`` (all batched along axis 0) sharded over ``mesh``."""
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec("batch")))


def replicate(tree, mesh: Mesh):
    """Place every leaf of ``tree`` whole on every device of ``mesh``."""
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))


def spans_processes(mesh: Mesh) -> bool:
    """Whether ``mesh`` holds devices of other processes (a multi-process run)."""
    me = jax.process_index()
    return any(d.process_index != me for d in mesh.devices.flat)


def gather(tree, mesh: Mesh):
    """Every leaf of ``tree`` (arrays sharded over ``mesh``) whole on this process's first device.

    One all-gather program for the whole tree (over gloo on CPUs, NCCL on GPUs); the values are
    copied, not recomputed, so the numbers are those of a single-process run.
    """
    full = jax.jit(lambda t: t, out_shardings=NamedSharding(mesh, PartitionSpec()))(tree)
    return jax.tree.map(lambda x: x.addressable_data(0), full)
