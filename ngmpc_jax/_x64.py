"""Imported first by every module that uses JAX: design and verification run in float64."""

import jax

jax.config.update("jax_enable_x64", True)
