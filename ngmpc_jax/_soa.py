"""Small-vector arithmetic on tuples of scalars.

The loop's states (plant ``xp``, observer ``xhat``) are tuples of scalars rather
than ``(n,)`` arrays. A step function written this way is still a
single-scenario function, but under ``jax.vmap`` every entry becomes its own
contiguous ``(B,)`` array (structure of arrays), and each step compiles to one
fused elementwise loop over the batch instead of small batched matrix products.
"""

from __future__ import annotations

__all__ = ["matvec", "dot", "to_tuple", "split"]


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
