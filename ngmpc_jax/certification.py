"""Certification of a parameter set on the nominal model (NumPy float64).

Certified means both, with the margins of ``[tuning]``:

* the spectral radius of the full ``(2n+2)``-state nominal loop at ``k_nl = 1``
  (:func:`ngmpc_jax.stability.closed_loop_matrix`) is at most ``1 - spectral_radius_margin``;
* ``(1 + knl_margin) k_nl(e_max)`` lies below the ``k_nl`` stability bound found by
  bisection (:func:`ngmpc_jax.stability.knl_stability_bound`).
"""

from __future__ import annotations

from . import _x64  # noqa: F401  (float64 on)

import numpy as np

from .config import Config
from .design import Params, make_design, static_from_config
from .model import plant_from_config
from .nonlinear_gain import k_nl_max
from .stability import closed_loop_matrix, knl_stability_bound

__all__ = ["certify"]


def certify(cfg: Config, p: Params) -> dict:
    """The certification figures of ``p`` (see the module docstring)."""
    plant = plant_from_config(cfg.plant)
    d = make_design(plant, p, static_from_config(cfg))
    rho = float(np.max(np.abs(np.linalg.eigvals(np.asarray(closed_loop_matrix(plant, d, 1.0), np.float64)))))
    knl = float(k_nl_max(p.k, p.e_max))
    bound = float(knl_stability_bound(plant, d, tol=1e-4))
    t = cfg.tuning
    lim = 1.0 - t.spectral_radius_margin
    ok_rho = rho <= lim
    ok_knl = (1.0 + t.knl_margin) * knl < bound
    return {"spectral_radius": rho, "spectral_radius_limit": lim, "spectral_radius_margin": t.spectral_radius_margin,
            "spectral_radius_ok": bool(ok_rho),
            "k_nl_at_e_max": knl, "knl_stability_bound": bound, "knl_margin": t.knl_margin,
            "k_nl_ok": bool(ok_knl), "certified": bool(ok_rho and ok_knl)}
