"""Objectives, tuners and Monte Carlo studies built on :mod:`ngmpc_jax`.

* :mod:`tuning.montecarlo`: robustness Monte Carlo over perturbed plants (``ngmpc montecarlo``);
* :mod:`tuning.params`: the map between the tuner's unconstrained numbers and k, e_max, R,
  alpha and the observer poles;
* :mod:`tuning.objective`: per-scenario losses from the smooth metrics and their
  aggregation (mean, CVaR, smooth maximum).

The gradient and grid tuners (``ngmpc tune``, ``ngmpc grid``) build on these; they are the
next piece of work (see the README's roadmap).
"""
