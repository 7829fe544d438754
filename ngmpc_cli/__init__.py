"""The ``ngmpc`` command line: the top layer over :mod:`ngmpc_jax` (the control library) and
:mod:`tuning` (tuners, Monte Carlo, studies). Nothing below imports it."""
