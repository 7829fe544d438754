"""Test settings: float64 everywhere (the package enables it) and strict dtype promotion."""

import os
from pathlib import Path

import jax
import pytest

import ngmpc_jax  # noqa: F401  (enables x64)

jax.config.update("jax_numpy_dtype_promotion", "strict")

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
