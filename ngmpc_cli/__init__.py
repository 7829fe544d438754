"""The ``ngmpc`` command line: the top layer over :mod:`ngmpc_jax` (the control library) and
:mod:`tuning` (tuners, Monte Carlo, studies). Nothing below imports it."""

# One XLA host device per core, before anything below imports JAX (the parser's controller
# registry does): sharded work (Monte Carlo, a population's generation) then uses every core.
# From 377f3a3 until this line the call in main._run came after that import and did nothing.
from ngmpc_jax.hostdevices import use_host_devices as _use_host_devices

_use_host_devices()
