"""Spreading a scenario batch over all devices with JAX's own sharding.

The rollout is elementwise across scenarios, so sharding the leading (batch) axis over a
one-dimensional mesh of every device needs no communication. :func:`per_device` runs the
*one-device* program on each device's slice of the batch and assembles the slices into one
array sharded over the mesh. It does not hand a partitioned program to XLA (``jit`` of sharded
arguments, or ``shard_map``): that compiles a different program, whose float32 arithmetic was
seen to differ from one device's by an ulp in the QP's search (and a stick-slip plant then
amplifies the ulp into a different trajectory), and left to the partitioner a ``while_loop``
over "any scenario still working" becomes an all-reduce at every iteration. Because each
scenario's numbers do not depend on the batch it is run in (``tests/test_rollout.py``, on
CPU), the results do not depend on the device count. On GPUs that batch-size independence is
not tested here (none was at hand): XLA may pick other kernels for other shapes there. The
caller says which inputs are batched: a shape cannot tell (a 3 x 3 plant matrix looks batched
in a batch of 3). A batch that does not divide by the device count is padded with copies of
its last scenario and the padding is cut off afterwards.

On a CPU host, ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` (set
before JAX is imported) makes N host devices, one per core. Several processes
(hosts) run the same program after ``jax.distributed.initialize()``
(:mod:`ngmpc_jax.distributed`): the mesh then holds every process's devices, each
process computes its devices' slices, and :func:`gather` gives every process the
whole result before anything converts it to NumPy.
"""

from __future__ import annotations

import functools

from . import _x64  # noqa: F401  (float64 on)

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

__all__ = ["batch_mesh", "pad_batch", "shard_batch", "replicate", "per_device", "first_rows", "spans_processes",
           "gather"]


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


def per_device(fn, mesh: Mesh, batched, shared):
    """``fn(batched, shared)`` (a jitted function of two pytrees) run by each of this process's
    devices of ``mesh`` on its own slice of ``batched`` (every leaf split along axis 0, which must
    divide by the mesh size) with the whole of ``shared`` (a pytree); the outputs (every leaf
    batched along axis 0) as one array sharded over ``mesh``, like ``jit`` of sharded arguments
    would give.

    Each device runs the program ``fn`` compiles for one device, so that the numbers are those of
    a one-device run (see the module docstring). The calls are dispatched one after the other
    and run at the same time (JAX dispatches asynchronously); the first call on each device
    compiles for that device. Every process passes the same arguments (as with ``jit``); each
    computes the slices of its own devices.
    """
    n = mesh.size
    me = jax.process_index()
    if not any(d.process_index == me for d in mesh.devices.flat):
        raise ValueError(f"per_device: the mesh holds none of process {me}'s devices; every process of a "
                         "multi-process run needs devices in it")
    if any(np.ndim(x) == 0 for x in jax.tree.leaves(batched)):
        raise ValueError("per_device: a batched leaf is a scalar; every batched leaf needs a leading batch axis")
    rows = {int(np.shape(x)[0]) for x in jax.tree.leaves(batched)}
    if len(rows) != 1 or next(iter(rows)) % n:
        raise ValueError(f"per_device: the batched leaves have {sorted(rows)} rows, not one count dividing by {n}")
    # every slice is cut before any device starts: a slice of an array on device 0 is queued on
    # device 0, and would wait there for device 0's run to end (measured: the two devices then ran
    # one after the other)
    pieces = _split(batched, n)
    parts = [(jax.device_put(pieces[i], d), jax.device_put(shared, d))
             for i, d in enumerate(mesh.devices.flat) if d.process_index == me]
    outs = [fn(b, s) for b, s in parts]
    # finished before anything else is queued: a program over several devices (the caller's
    # slicing of the sharded result) queued behind them deadlocked XLA's CPU thread pool (one
    # device's part waiting at its all-gather on the pool thread that the other device's run
    # needed; 2 of 10 runs on the 2-core VM, XLA's 40 s rendezvous timeout, then abort)
    jax.block_until_ready(outs)
    leaves, trees = zip(*(jax.tree.flatten(o) for o in outs))
    if any(np.ndim(x) == 0 for x in leaves[0]):
        raise ValueError("per_device: fn returned a scalar leaf; every output leaf needs the leading batch axis")
    split = NamedSharding(mesh, PartitionSpec("batch"))
    glob = [jax.make_array_from_single_device_arrays((x[0].shape[0] * n,) + x[0].shape[1:], split, list(x))
            for x in zip(*leaves)]
    return jax.tree.unflatten(trees[0], glob)


def first_rows(tree, n: int):
    """The first ``n`` rows of every leaf of ``tree`` (the padding of :func:`pad_batch` cut off).

    A leaf sharded over several devices (:func:`per_device`'s output) goes whole to the first
    device of its mesh and is cut there, as in a one-device run: ``n`` rows need not split evenly
    over the devices, and cut in place XLA returned the leaf replicated on every device, through an
    all-gather (twice the memory on 2 devices; a rollout with trajectories of B 8001 x 2000
    samples took 0.26 s against 0.09 s at B 8000, 2026-12-24). Leaves on one device, and tracers,
    are cut where they are.
    """
    def cut(x):
        if not isinstance(x, jax.core.Tracer) and len(x.sharding.device_set) > 1:
            x = jax.device_put(x, x.sharding.mesh.devices.flat[0])
        return x[:n]

    return jax.tree.map(cut, tree)


@functools.partial(jax.jit, static_argnums=1)
def _split(tree, n: int):
    """``tree`` cut along axis 0 into ``n`` equal pieces, in one program (a slice a leaf and a
    device each compiled on its own: 163 compiles in the first Monte Carlo call, 6.3 s)."""
    per = jax.tree.leaves(tree)[0].shape[0] // n
    return tuple(jax.tree.map(lambda x: x[i * per:(i + 1) * per], tree) for i in range(n))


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
