"""Hard limits of the rig and of certification, written once (NumPy-free, no JAX).

* ``PWM_LIMIT``: the valves' PWM is 8-bit, so ``|u| <= 255`` counts; no config or gain file
  may ask for more (paper, section 2).
* Certification floors: a controller is certified only with at least these margins
  (:mod:`ngmpc_jax.certification`), and ``ngmpc verify`` refuses a gain file that claims
  certification with less. ``[tuning]`` may ask for larger margins, never smaller.
"""

__all__ = ["PWM_LIMIT", "MIN_SPECTRAL_RADIUS_MARGIN", "MIN_KNL_MARGIN"]

PWM_LIMIT = 255.0
MIN_SPECTRAL_RADIUS_MARGIN = 0.02   # certified: spectral radius at k_nl = 1 at most 0.98
MIN_KNL_MARGIN = 0.2                # certified: 1.2 k_nl(e_max) below the k_nl stability bound
