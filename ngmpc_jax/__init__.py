"""ngmpc-jax: tuning nonlinear-gain constrained MPC (NG-CMPC) for pneumatic positioning.

The public names below load lazily, so that ``import ngmpc_jax.realtime`` (the
NumPy-only real-time controller) never imports JAX. Every module that uses JAX
enables its 64-bit mode first (design and verification run in float64);
rollouts may still run in float32 with ``dtype="float32"``.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "Config": "config", "ConfigError": "config", "load_config": "config", "parse_config": "config",
    "ControllerState": "controller", "controller_init": "controller", "controller_step": "controller",
    "Design": "design", "Params": "design", "Static": "design", "make_design": "design",
    "params_from_config": "design", "static_from_config": "design",
    "SmoothMetrics": "metrics", "StepMetrics": "metrics", "step_metrics_np": "metrics",
    "Plant": "model", "augment": "model", "plant_from_config": "model",
    "k_nl": "nonlinear_gain", "k_nl_max": "nonlinear_gain",
    "RolloutResult": "closed_loop", "rollout": "closed_loop", "rollout_jit": "closed_loop", "LoopSpec": "loop",
    "controllers": None,
    "RealtimeController": "realtime",
}

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name: str):
    if name in _EXPORTS:
        if _EXPORTS[name] is None:  # a subpackage
            value = importlib.import_module(f".{name}", __name__)
        else:
            value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'ngmpc_jax' has no attribute {name!r}")


def __dir__():
    return __all__
