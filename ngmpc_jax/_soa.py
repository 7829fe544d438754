"""Small-vector arithmetic on tuples of scalars.

The loop's states (plant ``xp``, observer ``xhat``) are tuples of scalars rather
than ``(n,)`` arrays. A step function written this way is still a
single-scenario function, but under ``jax.vmap`` every entry becomes its own
contiguous ``(B,)`` array (structure of arrays), and each step compiles to one
fused elementwise loop over the batch instead of small batched matrix products.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["matvec", "dot", "to_tuple", "split", "computed_once", "unfoldable_one"]


def dot(row, x):
    """``sum_j row[j] x[j]`` for an array row and a tuple ``x``."""
    acc = row[0] * x[0]
    for j in range(1, len(x)):
        acc = acc + row[j] * x[j]
    return acc


def matvec(M, x):
    """``M @ x`` as a tuple, for an ``(m, n)`` array (or nested tuple) ``M`` and an ``n``-tuple ``x``."""
    return tuple(dot(M[i], x) for i in range(len(M)))


def split(M):
    """A 1-D or 2-D array as (nested) tuples of scalars.

    Done once, outside the scan: under ``vmap`` with one matrix per scenario, every entry
    becomes its own contiguous ``(B,)`` array instead of a strided slice read at every step.
    """
    if M.ndim == 1:
        return tuple(M[i] for i in range(M.shape[0]))
    return tuple(split(M[i]) for i in range(M.shape[0]))


def to_tuple(v):
    """Split a 1-D array into a tuple of scalars."""
    return tuple(v[i] for i in range(v.shape[0]))


def computed_once(*xs) -> tuple:
    """``xs`` unchanged, bit for bit, but each computed once per sample by XLA's CPU backend.

    XLA's CPU fusion gives every output of the scanned loop body its own kernel and copies
    every *cheap* elementwise producer into each kernel that reads it. The controller's ``du``
    feeds the command, the four observer states and the metrics, so before this each of those
    kernels recomputed the whole law with its input checks: 795 elementwise operations per
    scenario-step where the law has about 130 (``python -m benchmarks.loop_profile``). XLA does
    not duplicate an expensive producer such as a floating-point division: it gets a kernel of
    its own whose result the consumers read. So each ``x`` is divided by a ``one`` that is 1 at
    run time but that XLA cannot fold: ``(bits(x) | 1) & 1``, 1 for every bit pattern of
    ``x``. ``x / 1`` is exact in IEEE 754 for every ``x`` (NaN, infinities and -0 included),
    so the numbers do not change in compiled code (eager XLA flushes subnormals, with or without
    it); it also stops XLA's algebraic rewrites across it (``x / 3 * 3`` is not folded to
    ``x``); gradients pass through unchanged (``d(x / 1) = dx``).
    Measured in :func:`ngmpc_jax.controller.controller_step` (docs/performance-history.md, 2026-12-22 and 2026-12-24).

    The ``one`` is made from ``x``'s own bits, so it has ``x``'s shape under any ``vmap``. Made
    from another array with fewer batch axes (it was the reference, until 2026-12-24), XLA
    rewrites ``x / broadcast(one)`` as ``x * broadcast(1 / one)``, the division leaves ``x``'s
    kernel and the duplication comes back: in the population evaluator, whose candidates share
    the scenarios' references, each of the four plant-state kernels recomputed the law (314
    instructions each against 49), and a one-device generation ran at half the speed of one
    device's share of a sharded one.

    The tangent is ``dx / one``, its ``one`` made from the *result*'s bits (:func:`_once_jvp`):
    differentiated as a plain division, the reverse pass keeps ``one(x)`` for the transpose, and
    the rematerialised block's kernel that stores it recomputed ``x``'s whole chain (the
    tuner's reverse pass: 1150 operations per step in that block, against 975 with the result's).
    """
    xs = tuple(jnp.asarray(x) for x in xs)
    for x in xs:
        if not jnp.issubdtype(x.dtype, jnp.floating):
            raise TypeError(f"computed_once takes floating-point arrays, not {x.dtype}")
    return tuple(_once(x) for x in xs)


@jax.custom_jvp
def _once(x):
    return x / unfoldable_one(x, x.dtype)


@_once.defjvp
def _once_jvp(primals, tangents):
    """``(x, dx)``, each computed once: ``dx`` is divided by a ``one`` of the result ``y``, which
    its own division kernel has computed already, so the stored residual costs a few operations."""
    (x,), (dx,) = primals, tangents
    y = _once(x)
    return y, dx / unfoldable_one(y, y.dtype)


def unfoldable_one(ref, dtype):
    """1 of ``dtype`` for every bit pattern of ``ref``, computed from those bits (``(bits | 1) & 1``)
    so that XLA cannot fold it (:func:`computed_once`; ``qp._z`` reads its loop's carry through it)."""
    ref = jnp.asarray(ref)
    ib = {2: jnp.int16, 4: jnp.int32, 8: jnp.int64}[ref.dtype.itemsize]
    return ((jax.lax.bitcast_convert_type(ref, ib) | 1) & 1).astype(dtype)
