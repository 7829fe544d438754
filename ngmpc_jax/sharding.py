"""Spreading a scenario batch over all devices with JAX's own sharding.

The rollout is elementwise across scenarios, so sharding the leading (batch)
axis over a one-dimensional mesh of every device needs no communication: each
device runs its slice of the scan. The caller says which inputs are batched:
a shape cannot tell (a 3 x 3 plant matrix looks batched in a batch of 3). A batch that does not divide by the device
count is padded with copies of its last scenario and the padding is cut off
afterwards, so results do not depend on the device count.

On a CPU host, ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` (set
before JAX is imported) makes N host devices, one per core. Several hosts run
the same program after ``jax.distributed.initialize()``.
"""

from __future__ import annotations

from . import _x64  # noqa: F401  (float64 on)

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

__all__ = ["batch_mesh", "pad_batch", "shard_batch", "replicate"]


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
