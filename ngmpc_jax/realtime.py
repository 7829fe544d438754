"""The real-time controller: NumPy and piqp (through qpsolvers) only; no JAX on this path.

:class:`RealtimeController` holds its own observer state and follows the loop
semantics of :mod:`ngmpc_jax.controller` exactly: at each sample,
``step(y_mm, r_mm)`` forms ``xs = [dxhat; k_nl(e) e]`` with ``e = yhat - r``,
takes the unconstrained optimum ``eta_u = -Omega^-1 Psi xs``, and if that
violates a constraint over the ``n_constrained`` samples (eq. 26, and the rate
limits if set) it solves the QP with piqp; then ``du = L(0)^T eta``,
``u = u(k-1) + du``, and the observer update of eq. (15).

It is built from plain arrays (a design from :func:`ngmpc_jax.make_design`
converted with ``np.asarray``, or a gain file), so the process that runs it
never needs JAX.
"""

from __future__ import annotations

import importlib
import math
import sys
from typing import Mapping

import numpy as np


def _import_qpsolvers():
    """Import qpsolvers without letting it pull in JAX.

    qpsolvers probes its optional JAX back-ends (jaxopt_osqp, qpax) at import time,
    and the probe imports ``jax.numpy`` whenever JAX is installed, costing about a
    second and a JAX runtime in a process that only needs piqp. If JAX is not loaded
    yet, it is marked unimportable while qpsolvers loads (those back-ends are then
    skipped), and unmarked afterwards. A process that already uses JAX is unaffected.
    """
    if "qpsolvers" in sys.modules or "jax" in sys.modules:
        return importlib.import_module("qpsolvers")
    blocked = [name for name in ("jax", "jaxopt", "qpax") if name not in sys.modules]
    for name in blocked:
        sys.modules[name] = None  # type: ignore[assignment]
    try:
        return importlib.import_module("qpsolvers")
    finally:
        for name in blocked:
            if sys.modules.get(name, 0) is None:
                del sys.modules[name]


qpsolvers = _import_qpsolvers()

__all__ = ["RealtimeController", "valve_duties", "PIQP_SETTINGS", "simulate_plant_loop"]

# piqp's defaults stop at 1e-8 absolute / 1e-9 relative on residuals, which can leave eta
# about 1e-4 from the optimum on this problem's scale; these make it agree with the exact
# active-set solution to about 1e-7 (tests/test_qp.py).
PIQP_SETTINGS = {"eps_abs": 1e-12, "eps_rel": 1e-12, "eps_duality_gap_abs": 1e-12, "eps_duality_gap_rel": 1e-12}

_GAIN_KEYS = ("A", "B", "L0", "Omega", "Psi", "K_obs", "M", "Mdu")


class RealtimeController:
    """NG-CMPC with observer, one sample per :meth:`step` call.

    ``gains`` holds ``A (n+1, n+1)``, ``B (n+1,)`` or ``(n+1, 1)``, ``L0 (N,)``,
    ``Omega (N, N)``, ``Psi (N, n+1)``, ``K_obs (n+1,)``, ``M (m, N)``,
    ``Mdu (m, N)``; the scalars are keyword arguments (PWM counts, mm).
    """

    def __init__(self, gains: Mapping[str, object], *, k: float, e_max: float, u_min: float = -255.0,
                 u_max: float = 255.0, du_min: float | None = None, du_max: float | None = None):
        g = {key: np.array(gains[key], dtype=np.float64) for key in _GAIN_KEYS}
        self.A = g["A"]
        self.B = g["B"].reshape(-1)
        self.L0 = g["L0"].reshape(-1)
        self.Omega = g["Omega"]
        self.Psi = g["Psi"]
        self.K_obs = g["K_obs"].reshape(-1)
        self.M = g["M"].reshape(-1, self.L0.size)
        self.Mdu = g["Mdu"].reshape(-1, self.L0.size)
        self.K_eta = np.linalg.solve(self.Omega, self.Psi)
        self.k = float(k)
        self.e_max = float(e_max)
        self.u_min, self.u_max = float(u_min), float(u_max)
        self.du_min = -math.inf if du_min is None else float(du_min)
        self.du_max = math.inf if du_max is None else float(du_max)
        self.has_rate_limits = du_min is not None or du_max is not None
        self.n_aug = self.A.shape[0]
        self.qp_solves = 0
        self._G, self._h_rate = self._constant_rows()
        self.reset()

    @classmethod
    def from_design(cls, design, params, static) -> "RealtimeController":
        """From a :class:`ngmpc_jax.design.Design` (its arrays are read with ``np.asarray``)."""
        gains = {key: np.asarray(getattr(design, key)) for key in _GAIN_KEYS}
        return cls(gains, k=float(params.k), e_max=float(params.e_max), u_min=static.u_min,
                   u_max=static.u_max, du_min=static.du_min, du_max=static.du_max)

    def reset(self) -> None:
        """Zero observer state and ``u(-1) = 0``."""
        self.xhat = np.zeros(self.n_aug)
        self.u_prev = 0.0

    # -- one sample ---------------------------------------------------------------------------

    def _constant_rows(self):
        """``G`` of ``G eta <= h`` (fixed) and the rate rows' part of ``h`` (fixed)."""
        G = [self.M, -self.M]
        h_rate = []
        if self.has_rate_limits:
            if math.isfinite(self.du_max):
                G.append(self.Mdu)
                h_rate.append(np.full(len(self.Mdu), self.du_max))
            if math.isfinite(self.du_min):
                G.append(-self.Mdu)
                h_rate.append(np.full(len(self.Mdu), -self.du_min))
        return np.vstack(G), np.concatenate(h_rate) if h_rate else np.zeros(0)

    def _constraints(self):
        """``G eta <= h`` for the current ``u(k-1)`` (only the amplitude bounds move)."""
        m = len(self.M)
        h = np.concatenate([np.full(m, self.u_max - self.u_prev), np.full(m, self.u_prev - self.u_min), self._h_rate])
        return self._G, h

    def step(self, y_mm: float, r_mm: float) -> float:
        """Measurement ``y(k)`` and reference ``r`` in mm -> valve command ``u(k)`` in PWM counts."""
        xh = self.xhat
        e = xh[-1] - r_mm
        g = math.cosh(self.k * min(max(e, -self.e_max), self.e_max))
        xs = xh.copy()
        xs[-1] = g * e
        eta = -(self.K_eta @ xs)
        G, h = self._constraints()
        if np.any(G @ eta > h):
            self.qp_solves += 1
            q = self.Psi @ xs
            sol = qpsolvers.solve_qp(self.Omega, q, G, h, solver="piqp", **PIQP_SETTINGS)
            if sol is not None:
                eta = _polish(self.Omega, q, G, h, sol)
            else:  # never expected (eta = 0 is feasible); fall back to holding u
                eta = np.zeros_like(eta)
        du = float(self.L0 @ eta)
        # Safeguard: u inside [u_min, u_max] and du inside the rate window, whatever the solver returned.
        lo = max(self.u_min - self.u_prev, self.du_min)
        hi = min(self.u_max - self.u_prev, self.du_max)
        du = min(max(du, lo), hi)
        u = self.u_prev + du
        self.xhat = self.A @ xh + self.B * du + self.K_obs * (y_mm - xh[-1])
        self.u_prev = u
        return u


def _polish(Omega, q, G, h, eta):
    """Exact solution on the active set piqp found (solution polishing, as OSQP does).

    The rows within ``1e-7 (1 + |h|)`` of their bound are taken as active and the KKT
    system ``[Omega G_A^T; G_A 0] [eta; lam] = [-q; h_A]`` is solved directly. The polished
    point is kept only if it is feasible and its multipliers are non-negative (then it is
    the exact optimum, to round-off); otherwise piqp's own solution stands. Interior-point
    solvers stop near the optimum (about 1e-8 in ``u`` here); polishing makes the
    real-time controller agree with the JAX loop and the generated C to round-off.
    """
    act = np.nonzero(G @ eta >= h - 1e-7 * (1.0 + np.abs(h)))[0]
    if act.size == 0 or act.size > eta.size:
        return eta
    Ga = G[act]
    n = eta.size
    K = np.zeros((n + act.size, n + act.size))
    K[:n, :n] = Omega
    K[:n, n:] = Ga.T
    K[n:, :n] = Ga
    try:
        z = np.linalg.solve(K, np.concatenate([-q, h[act]]))
    except np.linalg.LinAlgError:
        return eta
    cand, lam = z[:n], z[n:]
    if np.all(lam >= -1e-9 * (1.0 + np.max(np.abs(lam)))) and np.all(G @ cand <= h + 1e-9 * (1.0 + np.abs(h))):
        return cand
    return eta


def valve_duties(u_pwm: float, u_max: float = 255.0) -> tuple[int, int]:
    """Map ``u`` in PWM counts to the two valves' 8-bit duties ``(valve1, valve2)``.

    ``u > 0`` extends through valve 1, ``u < 0`` retracts through valve 2 (the
    paper's section 2); the other valve is off. ``|u|`` is rounded to the
    nearest count and limited to ``[0, 255]``.
    """
    if not math.isfinite(u_pwm):
        raise ValueError(f"u_pwm must be finite, got {u_pwm}")
    duty = int(min(255, max(0, round(abs(u_pwm) * 255.0 / u_max))))
    return (duty, 0) if u_pwm > 0 else (0, duty)


def simulate_plant_loop(controller: RealtimeController, Ap, Bp, Cp, r_mm: float, steps: int):
    """Plain loop: the plant of eq. (2) in NumPy (float64) driven by ``controller``.

    Returns ``(y_mm, u_pwm)`` arrays of length ``steps`` (same semantics as the JAX rollout).
    """
    Ap = np.asarray(Ap, dtype=np.float64)
    Bp = np.asarray(Bp, dtype=np.float64).reshape(-1)
    Cp = np.asarray(Cp, dtype=np.float64).reshape(-1)
    controller.reset()
    xp = np.zeros(Ap.shape[0])
    ys, us = np.zeros(steps), np.zeros(steps)
    for t in range(steps):
        y = float(Cp @ xp)
        u = controller.step(y, r_mm)
        xp = Ap @ xp + Bp * u
        ys[t], us[t] = y, u
    return ys, us
