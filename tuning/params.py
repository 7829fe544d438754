"""Tunable parameters: the one place where unconstrained numbers become physical ones.

The tuner moves an unconstrained vector ``theta`` (a dict of arrays, one entry per
tuned parameter); :func:`to_params` maps it into the bounds of a
:class:`TuningSpace`, and :func:`to_theta` is its inverse:

* ``k``, ``e_max``, ``R``: logarithmic squashing into ``[lo, hi]`` (``lo > 0``),
  ``x = exp(log lo + (log hi - log lo) sigmoid(theta))``;
* ``alpha``: ``x = lo + (hi - lo) sigmoid(theta)`` with ``0 <= lo < hi < 1``; the same linear
  squashing for the anti-hunting options ``deadband_mm`` and ``u_comp_pwm`` (issue 17), which
  may start at 0 (off) on a lower bound of 0: :func:`to_theta` then starts 0.1 % of the range
  inside it;
* ``poles`` (``n+1`` reals): sorted and distinct inside ``(lo, hi)`` with
  ``-1 < lo < hi < 1``, as cumulative sums of softmax gaps,
  ``p_i = lo + (hi - lo) sum_{j <= i} g_j`` with gaps
  ``g = m + (1 - (n+2) m) softmax(theta, 0)`` over ``n+2`` logits (the last fixed at
  0) and ``m = 1e-4``: every gap is at least ``m (hi - lo)``, so the poles never
  collide and pole placement stays well conditioned.

Untuned parameters keep the values of the base :class:`ngmpc_jax.Params`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ngmpc_jax.config import TUNABLE, TUNABLE_ALL, TuningConfig, check_fields, view
from ngmpc_jax.design import Params

__all__ = ["TuningSpace", "to_params", "to_theta", "TUNABLE", "OFF_AT_ZERO"]

_LOG = ("k", "e_max", "R")
_LINEAR = ("alpha", "deadband_mm", "u_comp_pwm")
# The anti-hunting options may start at 0 (off) on their lower bound 0: the search then starts at this fraction of
# the range inside it (3 um of dead band, 0.08 counts of compensation with the default bounds).
OFF_AT_ZERO = ("deadband_mm", "u_comp_pwm")
_OFF_START = 1e-3
_MIN_GAP = 1e-4  # smallest pole spacing, as a fraction of the poles' interval


_SPACE = ("tuned",) + TUNABLE_ALL


def _check_space(self):
    """The config's own checks of these fields (ConfigError, a ValueError, naming ``tuning.<field>``)."""
    check_fields("tuning", TuningConfig, {name: getattr(self, name) for name in _SPACE})


# Which parameters are tuned, and the bounds of each: the fields tuned, k, e_max, R, alpha and
# poles of the config's TuningConfig (its defaults, rules and meanings; no copies), built from a
# validated config by TuningSpace.from_config(cfg.tuning).
TuningSpace = view("TuningSpace", TuningConfig, _SPACE, module=__name__,
                   doc="Which parameters are tuned, and the bounds of each (a view of TuningConfig).",
                   namespace={"__post_init__": _check_space})


def _logit(p):
    return jnp.log(p) - jnp.log1p(-p)


def log_squash(t, lo: float, hi: float):
    """``exp(log lo + (log hi - log lo) sigmoid(t))``: any real ``t`` into ``(lo, hi)``, log-scaled."""
    return jnp.exp(jnp.log(lo) + (jnp.log(hi) - jnp.log(lo)) * jax.nn.sigmoid(t))


def log_unsquash(x, lo: float, hi: float):
    """The inverse of :func:`log_squash` (``lo < x < hi``)."""
    return _logit((jnp.log(x) - jnp.log(lo)) / (jnp.log(hi) - jnp.log(lo)))


def to_params(theta: dict, base: Params, space: TuningSpace) -> Params:
    """Physical parameters from the unconstrained ``theta`` (differentiable)."""
    out = base._asdict()
    for name in space.tuned:
        t = theta[name]
        lo, hi = getattr(space, name)
        if name in _LOG:
            out[name] = log_squash(t, lo, hi)
        elif name in _LINEAR:
            out[name] = lo + (hi - lo) * jax.nn.sigmoid(t)
        else:
            logits = jnp.concatenate([t, jnp.zeros(t.shape[:-1] + (1,), t.dtype)], axis=-1)
            n_gaps = logits.shape[-1]
            gaps = _MIN_GAP + (1.0 - n_gaps * _MIN_GAP) * jax.nn.softmax(logits, axis=-1)[..., :-1]
            out[name] = lo + (hi - lo) * jnp.cumsum(gaps, axis=-1)
    return Params(**out)


def to_theta(params: Params, space: TuningSpace) -> dict:
    """The unconstrained ``theta`` whose :func:`to_params` is ``params`` (values must lie inside the bounds)."""
    theta = {}
    for name in space.tuned:
        x = jnp.asarray(getattr(params, name), jnp.float64)
        lo, hi = getattr(space, name)
        if name in _LOG:
            theta[name] = log_unsquash(x, lo, hi)
        elif name in _LINEAR:
            frac = (x - lo) / (hi - lo)
            if name in OFF_AT_ZERO and lo == 0.0:   # a start of 0 (the option off) on the bound: just inside it
                frac = jnp.where(x == 0.0, _OFF_START, frac)
            theta[name] = _logit(frac)
        else:
            x = jnp.sort(x, axis=-1)
            frac = (x - lo) / (hi - lo)
            gaps = jnp.diff(frac, axis=-1, prepend=jnp.zeros(frac.shape[:-1] + (1,), frac.dtype))
            last = 1.0 - frac[..., -1:]
            n_gaps = gaps.shape[-1] + 1
            if bool(jnp.any(gaps <= _MIN_GAP)) or bool(jnp.any(last <= _MIN_GAP)):
                raise ValueError(f"observer poles {x} are closer than the tuner's minimum spacing "
                                 f"({_MIN_GAP:g} of the interval [{lo}, {hi}]) or outside it")
            gaps = (gaps - _MIN_GAP) / (1.0 - n_gaps * _MIN_GAP)
            last = (last - _MIN_GAP) / (1.0 - n_gaps * _MIN_GAP)
            # softmax logits relative to the fixed last logit 0: log(gap_i / gap_last)
            theta[name] = jnp.log(gaps) - jnp.log(last)
    return theta
