"""The QP's measured iteration bound, recorded in the gain file as ``mpc.qp.iteration_bound``.

NumPy only. For ``n_constrained > 1`` the dual active-set search (:mod:`ngmpc_jax.dual_qp`)
takes a state-dependent number of iterations, at most ``mpc.qp.max_iterations``. What a
real-time budget needs is the number it actually takes for this design: the largest count

* over the gain file's test vectors (the C's path, replayed with the file's own numbers), and
* over a stress set of :data:`STRESS_SAMPLES` states and previous inputs (:func:`stress_set`):
  the first points of a Halton sequence (deterministic, no random-number stream that could
  change with the NumPy version), mapped to observer states up to 1.5 times the largest the
  test vectors visit, tracking errors up to the whole reference range (denser near zero), and
  ``u(k-1)`` at ``u_min`` (a quarter), at ``u_max`` (a quarter) or anywhere between.

``stress_cut`` counts the stress instances the hard limit cut short (0 for every design tried;
``verify`` accepts a file with cuts, which the C reports as ``NGMPC_QP_CUT``, but says so).

Round-off decides near-ties between almost parallel rows (long ``n_constrained``, small
``alpha``): two correct implementations (NumPy, the C in double, the C in float) reach the
same optimum by paths of different lengths on about one instance in ten. So each instance is
solved as it is and again with ``z_u`` moved by :data:`PERTURBATION` (relative; far below
anything that changes ``u``, far above round-off), which samples the paths round-off can take.

It is measured, not proven: a state outside the stress set could take more (never more than
``max_iterations``, which ``verify`` requires to be at least this bound). ``ngmpc export``
writes it, ``ngmpc verify`` recomputes it, and the C harness reports the largest count of its
own replay against it.
"""

from __future__ import annotations

import numpy as np

from . import dual_qp

__all__ = ["STRESS_SAMPLES", "METHOD_TEXT", "LEGACY_METHOD_TEXTS", "KEYS", "halton", "stress_set", "iteration_bound"]

STRESS_SAMPLES = 1000
STRESS_PERTURBATIONS = 4       # extra solves per stress instance
TV_PERTURBATIONS = 8           # extra solves per constrained test-vector sample
PERTURBATION = 1e-12           # relative move of z_u in the extra solves
METHOD_TEXT = ("largest iteration count of the dual active-set search (violation tolerance with |z| + |z_u|) over "
               "the test vectors' constrained samples "
               "(the C's path; each solved as is and with 8 copies of z_u moved by 1e-12 relative) and a stress set "
               "of stress_samples Halton-sequence states and u(k-1) (as is and 4 moved copies each); "
               "docs/gain-file.md. Measured, not proven: max_iterations stays the hard limit")
# Files exported before the tolerance counted |z_u| (2026-12-22) say this; their counts were taken
# with the earlier search, so verify reads them without recomputing (as a file without the bound).
LEGACY_METHOD_TEXTS = frozenset({
    "largest iteration count of the dual active-set search over the test vectors' constrained samples "
    "(the C's path; each solved as is and with 8 copies of z_u moved by 1e-12 relative) and a stress set "
    "of stress_samples Halton-sequence states and u(k-1) (as is and 4 moved copies each); "
    "docs/gain-file.md. Measured, not proven: max_iterations stays the hard limit"})
KEYS = {"value", "test_vectors_max", "stress_max", "stress_samples", "stress_cut", "method"}
_PRIMES = (2, 3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37, 41, 43, 47, 53, 59, 61, 67, 71, 73, 79, 83)


def halton(n: int, dims: int) -> np.ndarray:
    """The points ``1 .. n`` of the Halton sequence in ``dims`` dimensions, ``(n, dims)`` in [0, 1)."""
    if dims > len(_PRIMES):
        raise ValueError(f"at most {len(_PRIMES)} dimensions, got {dims}")
    out = np.zeros((n, dims))
    for d in range(dims):
        b = _PRIMES[d]
        for i in range(n):
            f, x, k = 1.0, 0.0, i + 1
            while k:
                f /= b
                x += f * (k % b)
                k //= b
            out[i, d] = x
    return out


def stress_set(doc: dict, xhat_scale: np.ndarray, n: int = STRESS_SAMPLES):
    """``(xs, u_prev)`` of ``n`` stress instances: ``xs (n, na)`` the states the law is fed
    (``[dxhat; k_nl(e) e]``), ``u_prev (n,)``. ``xhat_scale (na,)``: the largest ``|xhat|`` per
    component over the test vectors."""
    mp, sf, ng = doc["mpc"], doc["safety"], doc["nonlinear_gain"]
    na = len(doc["augmented"]["A"])
    h = halton(n, na + 1)
    xs = np.empty((n, na))
    xs[:, :na - 1] = (2.0 * h[:, :na - 1] - 1.0) * 1.5 * np.asarray(xhat_scale[:na - 1], np.float64)
    e = (2.0 * h[:, na - 1] - 1.0) ** 3 * (sf["r_max_mm"] - sf["r_min_mm"])
    xs[:, na - 1] = np.cosh(ng["k"] * np.clip(e, -ng["e_max"], ng["e_max"])) * e
    w = h[:, na]
    u_min, u_max = mp["u_min"], mp["u_max"]
    u_prev = np.where(w < 0.25, u_min, np.where(w < 0.5, u_max, u_min + (2.0 * w - 1.0) * (u_max - u_min)))
    return xs, u_prev


def _test_vector_instances(doc: dict):
    """The test vectors through the C's path: the largest ``|xhat|`` per component, and the
    ``(xs, u_prev)`` of every sample whose search took at least one iteration."""
    from .gainfile import controller_from_document, test_vector_starts

    ctl = controller_from_document(doc, "dual")
    tv, sf, ng = doc["test_vectors"], doc["safety"], doc["nonlinear_gain"]
    starts = test_vector_starts(tv)
    xs, u_prev, scale = [], [], np.zeros(len(doc["augmented"]["A"]))
    for k, (y, r) in enumerate(zip(tv["y_mm"], tv["r_mm"])):
        if k in starts:
            ctl.reset(*starts[k])
        scale = np.maximum(scale, np.abs(ctl.xhat))
        x, up = ctl.xhat.copy(), ctl.u_prev
        ctl.step(y, r)
        if ctl.qp_iterations:
            r_c = min(max(r if np.isfinite(r) else ctl.r_last, sf["r_min_mm"]), sf["r_max_mm"])
            e = x[-1] - r_c
            x[-1] = np.cosh(ng["k"] * np.clip(e, -ng["e_max"], ng["e_max"])) * e
            if ctl.deadband == "freeze" and abs(e) < ctl.deadband_mm:
                x[-1] = 0.0   # the instance the step solved: the error state frozen in the band
            xs.append(x)
            u_prev.append(up)
    na = len(scale)
    return scale, np.asarray(xs, np.float64).reshape(-1, na), np.asarray(u_prev, np.float64)


def _max_iterations(doc: dict, xs, u_prev, perturbations: int):
    """The largest count over the instances, each solved as it is and with ``perturbations`` copies
    of ``z_u`` moved by :data:`PERTURBATION` relative (round-off's effect on near-ties); and how
    many searches the hard limit cut short."""
    mp, q = doc["mpc"], doc["mpc"]["qp"]
    facts = {k: np.asarray(q[k], np.float64) for k in ("Ghat", "nu", "Kz")}
    wiggle = np.vstack([np.zeros((1, len(facts["Kz"]))),
                        PERTURBATION * (2.0 * halton(perturbations, len(facts["Kz"])) - 1.0)])
    worst = cut = 0
    for x, up in zip(xs, u_prev):
        l, h = dual_qp.row_bounds(mp["n_constrained"], float(up), mp["u_min"], mp["u_max"], mp["du_min"],
                                  mp["du_max"])
        z_u = -(facts["Kz"] @ x)
        for w in wiggle:
            _, _, _, done, it = dual_qp.solve(facts, z_u * (1.0 + w), l, h, q["max_iterations"])
            worst = max(worst, it)
            cut += not done
    return worst, cut


def iteration_bound(doc: dict, samples: int = STRESS_SAMPLES) -> dict:
    """``mpc.qp.iteration_bound`` of a gain document (its QP numbers and test vectors)."""
    if doc["mpc"]["n_constrained"] == 1:
        return {"value": 0, "test_vectors_max": 0, "stress_max": 0, "stress_samples": 0, "stress_cut": 0,
                "method": "n_constrained = 1: no search (the clip of the unconstrained optimum is exact)"}
    scale, tv_xs, tv_up = _test_vector_instances(doc)
    tv_max, tv_cut = _max_iterations(doc, tv_xs, tv_up, TV_PERTURBATIONS)
    xs, u_prev = stress_set(doc, scale, samples)
    st_max, st_cut = _max_iterations(doc, xs, u_prev, STRESS_PERTURBATIONS)
    return {"value": int(max(tv_max, st_max)), "test_vectors_max": int(tv_max), "stress_max": int(st_max),
            "stress_samples": int(samples), "stress_cut": int(tv_cut + st_cut), "method": METHOD_TEXT}
