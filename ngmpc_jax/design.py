"""From tunable parameters to the controller's matrices: one traced, differentiable function.

Parameters and settings are apart (see ``shared/STYLE.md``):

* :class:`Params` is the pytree the tuner moves: ``k`` and ``e_max`` of the
  nonlinear gain (eq. 28), the weight ``R`` (eq. 19), the Laguerre pole
  ``alpha`` (eq. 18), the observer ``poles`` (eq. 15, ``(n+1,)``), and the
  anti-hunting options' ``deadband_mm`` and ``u_comp_pwm`` (issue 17; ``None``, no
  leaf, where a caller leaves them out: they act only where :class:`Static` switches them on).
* :class:`Static` holds what fixes the program's shape: horizons ``Np`` and
  ``N``, the number of constrained samples ``n_constrained``, the input limits
  (PWM counts) and the QP iteration limit. It is hashable and passed as a
  static argument to jitted entry points.

:func:`make_design` computes ``Omega, Psi, K_mpc, K_obs`` and the constraint
rows with ``jax.numpy``; nothing on this path is precomputed in NumPy, so
``jax.grad`` reaches R, alpha and the poles.
"""

from __future__ import annotations

from . import _x64  # noqa: F401  (float64 on)

import dataclasses
import math
from typing import NamedTuple

import jax.numpy as jnp

from . import dmpc, model, observer
from .config import Config, MPCConfig, default_of
from .qp import QPData, qp_data

__all__ = ["Params", "Static", "Design", "make_design", "params_from_config", "static_from_config"]


class Params(NamedTuple):
    """Tunable parameters (a pytree of arrays). Leaves may carry a leading batch axis."""

    k: object
    e_max: object
    R: object
    alpha: object
    poles: object
    deadband_mm: object = None   # half-width of the error dead band, mm ([anti_hunting])
    u_comp_pwm: object = None    # friction / dead-zone compensation amplitude, PWM counts ([anti_hunting])


@dataclasses.dataclass(frozen=True)
class Static:
    """Shape-fixing controller settings (static under ``jit``); the defaults are ``[mpc]``'s."""

    Np: int = default_of(MPCConfig, "Np")
    N: int = default_of(MPCConfig, "N")
    n_constrained: int = default_of(MPCConfig, "n_constrained")
    u_min: float = default_of(MPCConfig, "u_min")
    u_max: float = default_of(MPCConfig, "u_max")
    du_min: float | None = default_of(MPCConfig, "du_min")
    du_max: float | None = default_of(MPCConfig, "du_max")
    qp_iterations: int = default_of(MPCConfig, "qp_iterations")
    # Valid measurement and reference ranges, mm (ngmpc_jax.controller): a measurement outside
    # [y_min, y_max] is a sensor fault; a reference outside [r_min, r_max] is clamped.
    y_min: float = -math.inf
    y_max: float = math.inf
    r_min: float = -math.inf
    r_max: float = math.inf
    # The anti-hunting options ([anti_hunting]; ngmpc_jax.controller): off by default, and then the
    # step is the paper's, bit for bit. ``smooth_anti_hunting``: the gradient tuners' smooth forms, of the
    # widths below (mm), instead of the exact band and sign.
    deadband: str = "off"           # "off", "hold" or "freeze"
    friction_comp: bool = False
    smooth_anti_hunting: bool = False
    deadband_smooth_mm: float = 0.05
    comp_smooth_mm: float = 0.05

    @property
    def has_rate_limits(self) -> bool:
        return self.du_min is not None or self.du_max is not None

    @property
    def anti_hunting(self) -> bool:
        return self.deadband != "off" or self.friction_comp


class Design(NamedTuple):
    """Everything the loop needs, for one parameter set.

    Shapes for an ``n``-state plant, ``N`` Laguerre terms and ``m`` constrained samples:
    ``A (n+1, n+1)``, ``B (n+1, 1)``, ``C (1, n+1)``, ``Al (N, N)``, ``L0 (N,)``,
    ``Omega (N, N)``, ``Psi (N, n+1)``, ``K_mpc (n+1,)``, ``K_obs (n+1,)``,
    ``K_eta = Omega^-1 Psi (N, n+1)``, ``M (m, N)`` amplitude rows,
    ``Mdu (m, N)`` rate rows, and the state-independent QP data (:class:`ngmpc_jax.qp.QPData`).
    """

    A: object
    B: object
    C: object
    Al: object
    L0: object
    Omega: object
    Psi: object
    K_mpc: object
    K_obs: object
    K_eta: object
    M: object
    Mdu: object
    qp: QPData


def make_design(plant: model.Plant, params: Params, static: Static) -> Design:
    """Design the DMPC and observer for ``plant`` (the nominal model) and ``params``."""
    A, B, C = model.augment(plant.Ap, plant.Bp, plant.Cp)
    Omega, Psi, Al, L0 = dmpc.omega_psi(A, B, params.alpha, params.R, static.N, static.Np)
    K_eta = jnp.linalg.solve(Omega, Psi)
    K_mpc = L0 @ K_eta
    K_obs = observer.observer_gain(A, C, params.poles)
    M = dmpc.amplitude_rows(Al, L0, static.n_constrained)
    Mdu = dmpc.rate_rows(Al, L0, static.n_constrained)
    return Design(A, B, C, Al, L0, Omega, Psi, K_mpc, K_obs, K_eta, M, Mdu,
                  qp_data(Omega, Psi, L0, M, Mdu, static))


def params_from_config(cfg: Config) -> Params:
    """The config's tunable numbers (Table 1 for ``configs/paper.toml``). The controllers of the
    registry derive their variants from these (:mod:`ngmpc_jax.controllers.dmpc`: CMPC sets ``k = 0``)."""
    f = jnp.float64
    return Params(
        k=jnp.asarray(cfg.nonlinear_gain.k, f),
        e_max=jnp.asarray(cfg.nonlinear_gain.e_max, f),
        R=jnp.asarray(cfg.mpc.R, f),
        alpha=jnp.asarray(cfg.mpc.alpha, f),
        poles=jnp.asarray(cfg.observer.poles, f),
        deadband_mm=jnp.asarray(cfg.anti_hunting.deadband_mm, f),
        u_comp_pwm=jnp.asarray(cfg.anti_hunting.u_comp_pwm, f),
    )


def static_from_config(cfg: Config) -> Static:
    """The config's shape-fixing settings, limits and safety ranges."""
    m = cfg.mpc
    sf = cfg.safety_ranges()
    ah = cfg.anti_hunting
    return Static(Np=m.Np, N=m.N, n_constrained=m.n_constrained, u_min=m.u_min,
                  u_max=m.u_max, du_min=m.du_min, du_max=m.du_max,
                  qp_iterations=m.qp_iterations, y_min=sf[0], y_max=sf[1], r_min=sf[2], r_max=sf[3],
                  deadband=ah.deadband, friction_comp=ah.friction_comp,
                  deadband_smooth_mm=ah.deadband_smooth_mm, comp_smooth_mm=ah.comp_smooth_mm)
