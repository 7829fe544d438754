"""Plant model of eq. (1) and its augmentation with an embedded integrator, eqs. (4)-(9).

Notation (fixed for the whole package):

* plant, eqs. (1)-(3):  ``xp(k+1) = Ap xp(k) + Bp u(k)``, ``y(k) = Cp xp(k)``;
  ``xp`` has ``n`` entries, ``u`` is the valve command in PWM counts, ``y`` the
  rod position in mm, the sample time ``Ts`` is in s.
* augmented model, eqs. (5)-(9): ``x(k) = [dxp(k); y(k)]`` with
  ``dxp(k) = xp(k) - xp(k-1)`` and ``du(k) = u(k) - u(k-1)``::

      x(k+1) = A x(k) + B du(k),   y(k) = C x(k)
      A = [[Ap, 0], [Cp Ap, 1]],   B = [Bp; Cp Bp],   C = [0 ... 0, 1]

  ``A`` is ``(n+1, n+1)``, ``B`` is ``(n+1, 1)``, ``C`` is ``(1, n+1)``.

The functions take an array namespace (``jax.numpy`` by default, ``numpy`` for
the NumPy-only real-time path) so that one definition serves both.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ._soa import dot, matvec

__all__ = [
    "Plant",
    "PlantState",
    "plant_init",
    "plant_output",
    "plant_step",
    "plant_from_config",
    "augment",
    "augment_np",
    "step_response",
    "observability_matrix",
    "controllability_matrix",
    "is_observable_np",
    "is_controllable_np",
]


class Plant(NamedTuple):
    """Discrete state-space plant of eq. (1): ``Ap (n, n)``, ``Bp (n, 1)``, ``Cp (1, n)``."""

    Ap: object
    Bp: object
    Cp: object


def plant_from_config(plant_cfg, xp=None) -> Plant:
    """Build a :class:`Plant` of float64 arrays from a validated ``PlantConfig``."""
    if xp is None:
        from . import _x64  # noqa: F401, PLC0415
        import jax.numpy as xp  # noqa: PLC0415
    Ap = xp.asarray(np.asarray(plant_cfg.Ap, dtype=np.float64))
    Bp = xp.asarray(np.asarray(plant_cfg.Bp, dtype=np.float64).reshape(-1, 1))
    Cp = xp.asarray(np.asarray(plant_cfg.Cp, dtype=np.float64).reshape(1, -1))
    return Plant(Ap, Bp, Cp)


def augment(Ap, Bp, Cp, xp=None):
    """Augmented model ``(A, B, C)`` of eq. (8) from the plant of eq. (1)."""
    if xp is None:
        from . import _x64  # noqa: F401, PLC0415
        import jax.numpy as xp  # noqa: PLC0415
    n = Ap.shape[0]
    CA = Cp @ Ap
    top = xp.concatenate([Ap, xp.zeros((n, 1), dtype=Ap.dtype)], axis=1)
    bottom = xp.concatenate([CA, xp.ones((1, 1), dtype=Ap.dtype)], axis=1)
    A = xp.concatenate([top, bottom], axis=0)
    B = xp.concatenate([Bp, Cp @ Bp], axis=0)
    C = xp.concatenate([xp.zeros((1, n), dtype=Ap.dtype), xp.ones((1, 1), dtype=Ap.dtype)], axis=1)
    return A, B, C


def augment_np(Ap, Bp, Cp):
    """NumPy version of :func:`augment`."""
    return augment(np.asarray(Ap, float), np.asarray(Bp, float), np.asarray(Cp, float), xp=np)


def step_response(Ap, Bp, Cp, points, xp=None):
    """Step response and free-response rows of the plant at the samples ``points`` (each >= 1).

    Returns ``(S, F)``: ``S[j] = Cp (sum_{i < h} Ap^i) Bp``, the output ``h`` samples after a
    unit step of ``u`` from rest, and ``F[j] = Cp Ap^h``, the free response, for the points
    ``h`` in increasing order. ``Bp (n, 1)``, ``Cp (1, n)``; ``xp`` is the array namespace
    (``jax.numpy`` by default, traceable; ``numpy`` for the config's checks).
    """
    if xp is None:
        from . import _x64  # noqa: F401, PLC0415
        import jax.numpy as xp  # noqa: PLC0415
    rows, S = [], []
    M = xp.eye(Ap.shape[0], dtype=Ap.dtype)
    step = xp.zeros((1, Ap.shape[0]), Ap.dtype)   # Cp sum_{i<h} Ap^i
    for h in range(1, max(points) + 1):
        step = step + Cp @ M
        M = Ap @ M
        if h in points:
            rows.append((Cp @ M)[0])
            S.append((step @ Bp)[0, 0])
    return xp.stack(S), xp.stack(rows)


def observability_matrix(A, C, xp=np):
    """``[C; CA; ...; CA^(n-1)]``, shape ``(n, n)`` for one output."""
    rows = [C]
    for _ in range(A.shape[0] - 1):
        rows.append(rows[-1] @ A)
    return xp.concatenate(rows, axis=0)


def controllability_matrix(A, B, xp=np):
    """``[B, AB, ..., A^(n-1) B]``, shape ``(n, n)`` for one input."""
    cols = [B]
    for _ in range(A.shape[0] - 1):
        cols.append(A @ cols[-1])
    return xp.concatenate(cols, axis=1)


def _full_rank(M: np.ndarray) -> bool:
    # Relative tolerance on singular values: the companion-form plant has
    # entries of very different sizes (Cp ~ 1e-3), so scale before deciding.
    s = np.linalg.svd(M, compute_uv=False)
    return bool(s[-1] > 1e-10 * s[0])


def is_observable_np(A, C) -> bool:
    return _full_rank(observability_matrix(np.asarray(A, float), np.asarray(C, float)))


def is_controllable_np(A, B) -> bool:
    return _full_rank(controllability_matrix(np.asarray(A, float), np.asarray(B, float)))


class PlantState(NamedTuple):
    """Plant state in incremental coordinates (a tuple ``dxp`` of ``n`` scalars, ``y``, ``u_prev``).

    The plant of eq. (2) is simulated in the equivalent realisation of eqs. (4)
    and (7)::

        dxp(k+1) = Ap dxp(k) + Bp (u(k) - u(k-1)),   y(k+1) = y(k) + Cp dxp(k+1)

    which gives the same ``y`` as ``xp(k+1) = Ap xp(k) + Bp u(k)`` from rest
    (tested against a plain NumPy loop in the original coordinates). It is
    chosen for float32 rollouts: for the paper's companion-form plant ``xp``
    grows to ``y / 0.0016 ~ 1e5`` with cancellation in its last row, while
    ``dxp`` stays about a hundred times smaller.
    """

    dxp: tuple
    y: object
    u_prev: object


def plant_init(n: int, dtype) -> PlantState:
    """Plant at rest at ``y = 0`` with ``u(-1) = 0``."""
    from . import _x64  # noqa: F401, PLC0415
    import jax.numpy as jnp  # noqa: PLC0415

    z = jnp.zeros((), dtype)
    return PlantState(tuple(z for _ in range(n)), z, z)


def plant_output(plant: Plant, state: PlantState):
    """``y(k) = Cp xp(k)`` in mm (eq. 3 with ``Dp = 0``)."""
    return state.y


def plant_step(plant: Plant, state: PlantState, u) -> PlantState:
    """Advance one sample with ``u(k)`` applied over ``[k Ts, (k+1) Ts)`` (eqs. 2, 4, 7)."""
    du = u - state.u_prev
    Ax = matvec(plant.Ap, state.dxp)
    dxp = tuple(Ax[i] + plant.Bp[i][0] * du for i in range(len(Ax)))
    return PlantState(dxp, state.y + dot(plant.Cp[0], dxp), u)
