"""Spreading a scenario batch over all devices with JAX's own sharding.

The rollout is elementwise across scenarios, so sharding the leading (batch)
axis over a one-dimensional mesh of every device needs no communication: each
device runs its slice of the scan. A batch that does not divide by the device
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

__all__ = ["batch_mesh", "pad_batch", "shard_batch"]


def batch_mesh(devices=None) -> Mesh:
    """A 1-D mesh named ``"batch"`` over ``devices`` (default: all devices)."""
    devs = np.asarray(jax.devices() if devices is None else devices)
    return Mesh(devs.reshape(-1), ("batch",))


def pad_batch(tree, n_total: int, n_pad: int):
    """Pad every leaf with a leading axis of size ``n_total`` by ``n_pad`` copies of its last row."""
    if n_pad == 0:
        return tree

    def pad(x):
        x = jnp.asarray(x)
        if x.ndim == 0 or x.shape[0] != n_total:
            return x
        return jnp.concatenate([x, jnp.repeat(x[-1:], n_pad, axis=0)], axis=0)

    return jax.tree.map(pad, tree)


def shard_batch(tree, mesh: Mesh, batch_size: int):
    """Place leaves with a leading axis of ``batch_size`` sharded over ``mesh``; replicate the rest."""
    sharded = NamedSharding(mesh, PartitionSpec("batch"))
    replicated = NamedSharding(mesh, PartitionSpec())

    def put(x):
        x = jnp.asarray(x)
        spec = sharded if (x.ndim >= 1 and x.shape[0] == batch_size) else replicated
        return jax.device_put(x, spec)

    return jax.tree.map(put, tree)
