"""Objectives, tuners and Monte Carlo studies built on :mod:`ngmpc_jax`.

Data flows one way: config -> :mod:`tuning.batch` (the fixed scenario batch) ->
:mod:`tuning.problem` (parameter map of :mod:`tuning.params`, rollout, objective of
:mod:`tuning.objective`) -> :mod:`tuning.tuner` (optax, restarts) or :mod:`tuning.grid`
(grid / random search, Pareto front) -> :mod:`tuning.tune` (certification, held-out
evaluation) -> :mod:`tuning.report` (files). :mod:`tuning.montecarlo` is the robustness
Monte Carlo of ``ngmpc montecarlo``, also used for the held-out evaluation.
"""
