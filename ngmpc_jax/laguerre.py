"""Discrete-time Laguerre functions as in Liuping Wang's ``lagd``, eqs. (16)-(18).

``L(k) = [l_1(k), ..., l_N(k)]^T`` with ``L(k+1) = Al L(k)`` (eq. 17) and
``L(0) = sqrt(beta) [1, -alpha, alpha^2, ..., (-alpha)^(N-1)]^T`` (eq. 18),
``beta = 1 - alpha^2``, ``0 <= alpha < 1``. ``Al`` is lower-triangular Toeplitz
with first column ``[alpha, beta, -alpha beta, alpha^2 beta, ...]``.

The future control increments are ``du(k+i) = L(i)^T eta`` for the parameter
vector ``eta`` of ``N`` entries.
"""

from __future__ import annotations

# No JAX at import: ngmpc verify (design_np) calls lagd with xp=np in a process without JAX.
__all__ = ["lagd", "laguerre_sequence"]


def _powers(x, n, xp):
    """``[1, x, x^2, ..., x^(n-1)]`` by repeated products (smooth at x = 0)."""
    out = [xp.ones_like(x)]
    for _ in range(n - 1):
        out.append(out[-1] * x)
    return out


def lagd(alpha, N: int, xp=None):
    """Return ``(Al, L0)``: the ``(N, N)`` Laguerre matrix and ``L(0)`` of shape ``(N,)``."""
    if xp is None:
        from . import _x64  # noqa: F401, PLC0415  (float64 on)
        import jax.numpy as xp  # noqa: PLC0415
    alpha = xp.asarray(alpha)
    beta = 1.0 - alpha * alpha
    neg = _powers(-alpha, N, xp)  # (-alpha)^j
    first_col = [alpha] + [neg[j] * beta for j in range(N - 1)]
    cols = []
    for i in range(N):
        col = [xp.zeros_like(alpha)] * i + first_col[: N - i]
        cols.append(xp.stack(col))
    Al = xp.stack(cols, axis=1)
    L0 = xp.sqrt(beta) * xp.stack(neg)
    return Al, L0


def laguerre_sequence(Al, L0, length: int, xp=None):
    """``[L(0), L(1), ..., L(length-1)]`` stacked as ``(length, N)``."""
    if xp is None:
        from . import _x64  # noqa: F401, PLC0415  (float64 on)
        import jax.numpy as xp  # noqa: PLC0415
    out = [L0]
    for _ in range(length - 1):
        out.append(Al @ out[-1])
    return xp.stack(out)
