"""ngmpc-jax: tuning nonlinear-gain constrained MPC (NG-CMPC) for pneumatic positioning.

Design and verification run in float64, so importing the package enables JAX's
64-bit mode (``jax_enable_x64``); rollouts may still run in float32 by asking
for ``dtype="float32"``.
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from .config import Config, ConfigError, load_config, parse_config  # noqa: E402
from .controller import ControllerState, controller_init, controller_step  # noqa: E402
from .design import Design, Params, Static, make_design, params_from_config, static_from_config  # noqa: E402
from .metrics import SmoothMetrics, StepMetrics, step_metrics_np  # noqa: E402
from .model import Plant, augment, plant_from_config  # noqa: E402
from .nonlinear_gain import k_nl, k_nl_max  # noqa: E402
from .rollout import RolloutResult, rollout, rollout_jit  # noqa: E402

__version__ = "0.1.0"

__all__ = [
    "Config", "ConfigError", "load_config", "parse_config",
    "ControllerState", "controller_init", "controller_step",
    "Design", "Params", "Static", "make_design", "params_from_config", "static_from_config",
    "SmoothMetrics", "StepMetrics", "step_metrics_np",
    "Plant", "augment", "plant_from_config",
    "k_nl", "k_nl_max",
    "RolloutResult", "rollout", "rollout_jit",
    "__version__",
]
