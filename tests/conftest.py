"""Test settings: float64 everywhere (the package enables it) and strict dtype promotion."""

import os
from pathlib import Path

import jax
import pytest

import ngmpc_jax  # noqa: F401  (enables x64)

jax.config.update("jax_numpy_dtype_promotion", "strict")

# On CI (CI=true) the property tests draw a fixed set of examples: a clean clone has no example
# database, and a red build must not depend on the draw. Locally they stay random (and remember
# failures). A local random run found one QP instance (seed 1375, m 6, no rates, scale 138) whose
# answer violates a future-sample bound by 4e-5 PWM counts; see the project notes.
from hypothesis import settings as _hyp_settings  # noqa: E402

_hyp_settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
    _hyp_settings.load_profile("ci")

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper.toml"


@pytest.fixture(scope="session")
def paper_cfg():
    return ngmpc_jax.load_config(PAPER)


@pytest.fixture(scope="session")
def paper_design(paper_cfg):
    plant = ngmpc_jax.plant_from_config(paper_cfg.plant)
    params = ngmpc_jax.params_from_config(paper_cfg)
    static = ngmpc_jax.static_from_config(paper_cfg)
    return plant, params, static, ngmpc_jax.make_design(plant, params, static)
