"""Objectives, tuners and Monte Carlo studies built on :mod:`ngmpc_jax` (see the README's roadmap).

Nothing is exported yet: the tuner and the Monte Carlo runner are separate issues.
"""
