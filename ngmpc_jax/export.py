"""Export fixed gains: the gain document, its test vectors, and the files of ``ngmpc export``.

:func:`gain_document` designs the controller of a config (float64), certifies it
(:mod:`ngmpc_jax.certification`), records test vectors with the JAX rollout and
returns the document of :mod:`ngmpc_jax.gainfile` (without its checksum, which
:func:`ngmpc_jax.gainfile.dumps` adds). Keys are documented in ``docs/gain-file.md``.
"""

from __future__ import annotations

from . import _x64  # noqa: F401  (float64 on)

import hashlib
import json
import time

import numpy as np

from .certification import certify
from .closed_loop import rollout
from .config import Config, ConfigError, config_to_dict
from .design import Params, make_design, static_from_config
from .gainfile import SCHEMA
from .model import plant_from_config
from .qp import default_iterations

__all__ = ["gain_document", "TEST_VECTOR_SAMPLES", "QP_TOLERANCE"]

TEST_VECTOR_SAMPLES = 1200
QP_TOLERANCE = 1e-9  # relative tolerance of the multiplier signs (ngmpc_jax/qp.py)


def _l(x):
    return np.asarray(x, np.float64).tolist()


def gain_document(cfg: Config, params: Params, *, force: bool = False, montecarlo: dict | None = None,
                  version: str = "") -> dict:
    """The gain file of ``params`` on ``cfg`` (raises ConfigError if not certified and not ``force``)."""
    cert = certify(cfg, params)
    if not cert["certified"] and not force:
        why = []
        if not cert["spectral_radius_ok"]:
            why.append(f"spectral radius {cert['spectral_radius']:.4f} > {cert['spectral_radius_limit']:.4f}")
        if not cert["k_nl_ok"]:
            why.append(f"(1 + {cert['knl_margin']:g}) k_nl(e_max) = {(1 + cert['knl_margin']) * cert['k_nl_at_e_max']:.4f}"
                       f" >= bound {cert['knl_stability_bound']:.4f}")
        raise ConfigError(f"not certified: {'; '.join(why)} (use --force to export anyway, marked certified: false)")
    plant = plant_from_config(cfg.plant)
    static = static_from_config(cfg)
    d = make_design(plant, params, static)
    r = float(max(cfg.experiment.distances_mm))
    T = TEST_VECTOR_SAMPLES
    res = rollout(params, np.asarray([r]), plant, static=static, steps=T, Ts=cfg.plant.Ts,
                  band=cfg.experiment.settling_band, dtype="float64", trajectories=True)
    ys, us = np.asarray(res.ys[0], np.float64), np.asarray(res.us[0], np.float64)
    u_prev = np.concatenate([[0.0], us[:-1]])
    at_limit = (np.abs(us - cfg.mpc.u_max) < 1e-9) | (np.abs(us - cfg.mpc.u_min) < 1e-9)
    if static.du_max is not None:
        at_limit |= np.abs(us - u_prev - static.du_max) < 1e-9
    if static.du_min is not None:
        at_limit |= np.abs(us - u_prev - static.du_min) < 1e-9
    cfg_hash = hashlib.sha256(json.dumps(config_to_dict(cfg), sort_keys=True).encode()).hexdigest()
    q = d.qp
    return {
        "schema": SCHEMA,
        "sample_time_s": float(cfg.plant.Ts),
        "units": {"y": "mm", "r": "mm", "u": "PWM counts (+ extends through valve 1, - retracts through valve 2)",
                  "du": "PWM counts per sample", "time": "s"},
        "plant": {"Ap": _l(plant.Ap), "Bp": _l(plant.Bp.reshape(-1)), "Cp": _l(plant.Cp.reshape(-1))},
        "augmented": {"A": _l(d.A), "B": _l(d.B.reshape(-1)), "C": _l(d.C.reshape(-1))},
        "laguerre": {"alpha": float(params.alpha), "N": static.N, "Al": _l(d.Al), "L0": _l(d.L0)},
        "mpc": {"Np": static.Np, "R": float(params.R), "Omega": _l(d.Omega), "Psi": _l(d.Psi), "K_mpc": _l(d.K_mpc),
                "K_eta": _l(d.K_eta), "n_constrained": static.n_constrained, "M": _l(d.M), "Mdu": _l(d.Mdu),
                "u_min": float(static.u_min), "u_max": float(static.u_max),
                "du_min": None if static.du_min is None else float(static.du_min),
                "du_max": None if static.du_max is None else float(static.du_max),
                "qp": {"method": "primal-active-set", "max_iterations": default_iterations(static),
                       "tolerance": QP_TOLERANCE, "G": _l(q.G), "W": _l(q.W), "H": _l(q.H)}},
        "observer": {"poles": _l(params.poles), "K_obs": _l(d.K_obs),
                     "form": "predictor: xhat(k+1) = A xhat(k) + B du(k) + K_obs (y(k) - C xhat(k))"},
        "nonlinear_gain": {"k": float(params.k), "e_max": float(params.e_max),
                           "form": "k_nl(e) = cosh(k * min(max(e, -e_max), e_max)), e = C xhat(k) - r"},
        "certification": {"spectral_radius": cert["spectral_radius"],
                          "spectral_radius_limit": cert["spectral_radius_limit"],
                          "k_nl_at_e_max": cert["k_nl_at_e_max"], "knl_stability_bound": cert["knl_stability_bound"],
                          "knl_margin": cert["knl_margin"],
                          "montecarlo_failure_rate": None if montecarlo is None else montecarlo["failure_rate"],
                          "montecarlo_scenarios": None if montecarlo is None else montecarlo["n_scenarios"],
                          "certified": bool(cert["certified"])},
        "provenance": {"package_version": version, "config_source": str(cfg.source), "config_sha256": cfg_hash,
                       "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())},
        "test_vectors": {"r_mm": [r] * T, "y_mm": _l(ys), "u_pwm": _l(us), "constrained_samples": int(at_limit.sum())},
    }
