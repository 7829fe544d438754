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

from . import dual_qp
from .nonlinear_gain import scaled_error
from .limits import PWM_LIMIT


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

__all__ = ["RealtimeController", "valve_duties", "PIQP_SETTINGS", "simulate_plant_loop", "Y_INVALID", "R_INVALID",
           "R_CLAMPED", "QP_CUT"]

# piqp's defaults stop at 1e-8 absolute / 1e-9 relative on residuals, which can leave eta
# about 1e-4 from the optimum on this problem's scale; with these it lands within about 1e-7,
# and the polish (below) makes the answer exact.
PIQP_SETTINGS = {"eps_abs": 1e-12, "eps_rel": 1e-12, "eps_duality_gap_abs": 1e-12, "eps_duality_gap_rel": 1e-12}

# Status bits of the last step, as ngmpc_jax.controller and the generated C define them.
Y_INVALID, R_INVALID, R_CLAMPED, QP_CUT = 1, 2, 4, 8

_GAIN_KEYS = ("A", "B", "L0", "Omega", "Psi", "K_obs", "M", "Mdu")


class RealtimeController:
    """NG-CMPC with observer, one sample per :meth:`step` call (loop semantics of
    :mod:`ngmpc_jax.controller`, input checks included).

    ``gains`` holds ``A (n+1, n+1)``, ``B (n+1,)`` or ``(n+1, 1)``, ``L0 (N,)``,
    ``Omega (N, N)``, ``Psi (N, n+1)``, ``K_obs (n+1,)``, ``M (m, N)``,
    ``Mdu (m, N)``; the scalars are keyword arguments (PWM counts, mm).

    ``solver``:

    * ``"piqp"`` (default): the unconstrained optimum, and piqp (through qpsolvers)
      whenever it violates a constraint; piqp's answer is then polished exactly: the
      projection (:mod:`ngmpc_jax.dual_qp`) onto the constraints piqp found active, kept
      once it satisfies every constraint. An implementation independent of the C's.
    * ``"dual"``: the generated C's own path, with the C's numbers: ``K_mpc`` for
      ``n_constrained = 1``, otherwise ``Kz``, ``Ghat``, ``nu``, ``c`` and the dual
      active-set search of :mod:`ngmpc_jax.dual_qp`. ``qp`` (a dict of those arrays and
      ``max_iterations``) gives the numbers; by default they are computed from ``gains``.

    Start with :meth:`reset` (the measured position and the command being applied; the
    constructor starts at 0 mm, 0 counts), then one :meth:`step` per sample; :meth:`applied`
    tells it the command the drive actually applied when that differs from the step's.

    After each step, ``status`` holds the sample's status bits and ``qp_iterations`` the
    dual search's iterations (``solver="dual"``; 0 otherwise), as the C's state does.
    """

    def __init__(self, gains: Mapping[str, object], *, k: float, e_max: float, u_min: float = -PWM_LIMIT,
                 u_max: float = PWM_LIMIT, du_min: float | None = None, du_max: float | None = None,
                 y_min: float = -math.inf, y_max: float = math.inf, r_min: float = -math.inf,
                 r_max: float = math.inf, solver: str = "piqp", qp: Mapping[str, object] | None = None,
                 K_mpc=None, deadband: str = "off", deadband_mm: float = 0.0, friction_comp: bool = False,
                 u_comp_pwm: float = 0.0):
        if solver not in ("piqp", "dual"):
            raise ValueError(f"solver must be 'piqp' or 'dual', got {solver!r}")
        if deadband not in ("off", "hold", "freeze"):
            raise ValueError(f"deadband must be 'off', 'hold' or 'freeze', got {deadband!r}")
        # The anti-hunting options (ngmpc_jax.controller, exact rules; off by default).
        self.deadband, self.deadband_mm = deadband, float(deadband_mm)
        self.friction_comp, self.u_comp_pwm = bool(friction_comp), float(u_comp_pwm)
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
        self.K_mpc = self.L0 @ self.K_eta if K_mpc is None else np.asarray(K_mpc, np.float64).reshape(-1)
        self.k = float(k)
        self.e_max = float(e_max)
        self.u_min, self.u_max = float(u_min), float(u_max)
        self.du_min = -math.inf if du_min is None else float(du_min)
        self.du_max = math.inf if du_max is None else float(du_max)
        self.has_rate_limits = du_min is not None or du_max is not None
        self.y_min, self.y_max, self.r_min, self.r_max = float(y_min), float(y_max), float(r_min), float(r_max)
        self.solver = solver
        self.n_aug = self.A.shape[0]
        self.m = len(self.M)
        self.qp_solves = 0
        self._G = dual_qp.stack_rows(self.M, self.Mdu, self.has_rate_limits)
        if qp is None:
            qp = dict(dual_qp.prepare(self.Omega, self.Psi, self._G, self.L0))
            qp["max_iterations"] = dual_qp.default_iterations(self.m, self.L0.size, self.has_rate_limits)
        self._qp = {key: (np.asarray(v, np.float64) if key != "max_iterations" else int(v)) for key, v in qp.items()}
        self.status = 0
        self.qp_iterations = 0
        self.reset()

    @classmethod
    def from_design(cls, design, params, static, solver: str = "piqp") -> "RealtimeController":
        """From a :class:`ngmpc_jax.design.Design` (its arrays are read with ``np.asarray``)."""
        gains = {key: np.asarray(getattr(design, key)) for key in _GAIN_KEYS}
        ah = {}
        if static.deadband != "off":
            ah.update(deadband=static.deadband, deadband_mm=float(params.deadband_mm))
        if static.friction_comp:
            ah.update(friction_comp=True, u_comp_pwm=float(params.u_comp_pwm))
        return cls(gains, k=float(params.k), e_max=float(params.e_max), u_min=static.u_min,
                   u_max=static.u_max, du_min=static.du_min, du_max=static.du_max, y_min=static.y_min,
                   y_max=static.y_max, r_min=static.r_min, r_max=static.r_max, solver=solver, **ah)

    def reset(self, y0_mm: float = 0.0, u0_pwm: float = 0.0) -> None:
        """Start (or restart) at rest at the measured position ``y0_mm`` with the command ``u0_pwm``
        being applied (the bumpless start; docs/gain-file.md, "init and applied").

        ``xhat = (0, ..., 0, y0')`` with ``y0' = y0_mm`` if finite, else 0, clipped to
        ``[y_min, y_max]``; ``u(-1) = u0_pwm`` if finite, else 0, clipped to ``[u_min, u_max]``;
        the last valid reference ``y0'`` clipped to ``[r_min, r_max]``; status and QP iterations 0.
        At rest with ``r = y0`` the first command is then ``u0`` exactly. The defaults give the old
        start: zero observer state, ``u(-1) = 0``, last valid reference 0 mm.
        """
        y0, u0 = float(y0_mm), float(u0_pwm)
        y0 = min(max(y0 if math.isfinite(y0) else 0.0, self.y_min), self.y_max)
        u0 = min(max(u0 if math.isfinite(u0) else 0.0, self.u_min), self.u_max)
        self.xhat = np.zeros(self.n_aug)
        self.xhat[-1] = y0
        self.u_prev = u0
        self.r_last = min(max(y0, self.r_min), self.r_max)
        self.c_last = 0.0
        self.status = 0
        self.qp_iterations = 0

    def applied(self, u_pwm: float) -> None:
        """The command actually applied after the last :meth:`step`, where the drive clipped,
        rounded or interlocked it: ``u_a`` clipped to ``[u_min, u_max]``; ``xhat += B (u_a - u(k-1))``
        (kept only if every entry is finite) and ``u(k-1) = u_a``. A non-finite ``u_pwm`` changes
        nothing. The observer update is linear in ``du``, so the next step sees the state it would
        have seen had the step produced ``u_a`` (to round-off)."""
        u = float(u_pwm)
        if not math.isfinite(u):
            return
        if self.friction_comp:   # u_pwm is the command sent; the law's is u_pwm - c_last
            u = u - self.c_last
        u = min(max(u, self.u_min), self.u_max)
        xn = self.xhat + self.B * (u - self.u_prev)
        if np.all(np.isfinite(xn)):
            self.xhat = xn
        self.u_prev = u

    # -- one sample ---------------------------------------------------------------------------

    def _bounds(self):
        return dual_qp.row_bounds(self.m, self.u_prev, self.u_min, self.u_max,
                                  None if not self.has_rate_limits else self.du_min,
                                  None if not self.has_rate_limits else self.du_max)

    def _du_piqp(self, xs):
        eta = -(self.K_eta @ xs)
        l, h = self._bounds()
        G = self._G
        Geta = G @ eta
        if np.all(Geta <= h) and np.all(Geta >= l):
            return float(self.L0 @ eta), False
        self.qp_solves += 1
        fh, fl = np.isfinite(h), np.isfinite(l)
        Gi = np.vstack([G[fh], -G[fl]])
        hi = np.concatenate([h[fh], -l[fl]])
        sol = qpsolvers.solve_qp(self.Omega, self.Psi @ xs, Gi, hi, solver="piqp", **PIQP_SETTINGS)
        z, done = _polish(self._qp, G, -(self._qp["Kz"] @ xs), l, h, sol)
        return float(self.L0 @ (self._qp["T"] @ z)), not done

    def _du_dual(self, xs, lo, hi):
        if self.m == 1:
            du = float(-(self.K_mpc @ xs))
            if not lo <= du <= hi:
                self.qp_solves += 1
            return du, False
        q = self._qp
        z_u = -(q["Kz"] @ xs)
        l, h = self._bounds()
        z, slots, _, done, self.qp_iterations = dual_qp.solve(q, z_u, l, h, q["max_iterations"])
        if np.any(slots >= 0):
            self.qp_solves += 1
        return float(q["c"] @ z), not done

    def step(self, y_mm: float, r_mm: float) -> float:
        """Measurement ``y(k)`` and reference ``r`` in mm -> valve command ``u(k)`` in PWM counts."""
        y, r = float(y_mm), float(r_mm)
        status = 0
        self.qp_iterations = 0
        if math.isfinite(r):
            r_c = min(max(r, self.r_min), self.r_max)
        else:
            r_c = min(max(self.r_last, self.r_min), self.r_max)
            status |= R_INVALID
        if r_c != (r if math.isfinite(r) else self.r_last):
            status |= R_CLAMPED
        y_ok = math.isfinite(y) and self.y_min <= y <= self.y_max
        xh = self.xhat
        lo = max(self.u_min - self.u_prev, self.du_min)
        hi = min(self.u_max - self.u_prev, self.du_max)
        e = float(xh[-1] - r_c)
        in_band = self.deadband != "off" and abs(e) < self.deadband_mm
        if y_ok:
            xs = xh.copy()
            xs[-1] = float(scaled_error(xh[-1] - r_c, self.k, self.e_max, np))
            if in_band and self.deadband == "freeze":
                xs[-1] = 0.0   # the integral action frozen in the band
            du, cut = self._du_piqp(xs) if self.solver == "piqp" else self._du_dual(xs, lo, hi)
            if cut:
                status |= QP_CUT
            if not math.isfinite(du):
                du = 0.0
            if in_band and self.deadband == "hold":
                du = 0.0       # the command held in the band
            innovation = y - xh[-1]
        else:
            status |= Y_INVALID
            du = -self.u_prev  # a fault shuts the valves, as fast as the rate limits allow
            innovation = 0.0
        du = min(max(du, lo), hi)
        u_raw = self.u_prev + du
        u = min(max(u_raw, self.u_min), self.u_max)
        if u != u_raw:
            du = u - self.u_prev
        xn = self.A @ xh + self.B * du + self.K_obs * innovation
        if np.all(np.isfinite(xn)):
            self.xhat = xn
        self.u_prev = u
        self.r_last = r_c
        self.status = status
        if not self.friction_comp:
            return u
        c = 0.0 if (in_band or not y_ok) else self.u_comp_pwm * ((e < 0) - (e > 0))
        u_out = min(max(u + c, self.u_min), self.u_max)
        self.c_last = u_out - u
        return u_out


def _polish(facts, G, z_u, l, h, eta_piqp):
    """The exact optimum from piqp's answer: the projection onto the constraints it found active.

    Interior-point solvers stop near the optimum (about 1e-8 in ``u`` here, with the
    near-active constraints not exactly at their bounds). The rows within ``1e-6 (1 + |bound|)``
    of a bound at piqp's point are taken as candidates. First the projection onto them as
    equalities (:func:`_projection`, one QR of at most ``N`` rows) is tried: it is the optimum
    when every multiplier is nonnegative and every row holds (the KKT conditions). Otherwise,
    the projection onto the candidates as inequalities is computed exactly
    (:func:`ngmpc_jax.dual_qp.solve`) and kept once it satisfies every other row (then it is the
    optimum of the whole problem: the candidate set's feasible region contains the whole
    problem's); rows it violates join the candidates. Without a piqp answer, all rows are
    candidates. Returns ``(z, done)``.
    """
    Ghat, nu = facts["Ghat"], facts["nu"]
    P = len(nu)
    if eta_piqp is None:
        cand = np.ones(P, bool)
    else:
        g = G @ eta_piqp
        tol = 1e-6 * (1.0 + np.abs(np.where(np.isfinite(h), h, 0.0)) + np.abs(np.where(np.isfinite(l), l, 0.0)))
        up, lo = g >= h - tol, g <= l + tol
        cand = up | lo
        z = _projection(Ghat, nu, z_u, l, h, up, lo)
        if z is not None and not _violated(Ghat, nu, z, z_u, l, h).any():
            return z, True
    for _ in range(P + 1):
        sub = {"Ghat": Ghat[cand], "nu": nu[cand]}
        z, _, _, done, _ = dual_qp.solve(sub, z_u, l[cand], h[cand], dual_qp.default_iterations(P, len(z_u), False))
        viol = _violated(Ghat, nu, z, z_u, l, h) & ~cand
        if not viol.any():
            return z, done
        cand = cand | viol
    return z, False


def _violated(Ghat, nu, z, z_u, l, h):
    """The rows ``z`` violates beyond round-off (:mod:`ngmpc_jax.dual_qp`'s tolerance)."""
    eps = np.finfo(np.float64).eps
    Gz = Ghat @ z
    mag = np.abs(Ghat) @ (np.abs(z) + np.abs(z_u))
    with np.errstate(invalid="ignore"):
        v_up = nu * Gz - h
        v_lo = l - nu * Gz
    tau = dual_qp.TOL_FACTOR * eps * (nu * mag + np.abs(np.where(np.isfinite(h), h, 0.0)))
    tau_l = dual_qp.TOL_FACTOR * eps * (nu * mag + np.abs(np.where(np.isfinite(l), l, 0.0)))
    return (nu > 0) & (((v_up > tau) & np.isfinite(h)) | ((v_lo > tau_l) & np.isfinite(l)))


def _projection(Ghat, nu, z_u, l, h, up, lo):
    """``argmin |z - z_u|^2`` with the rows ``up`` at their upper bounds and ``lo`` at their
    lower ones, as equalities: ``z = z_u - A^T lam`` with ``A A^T lam = A z_u - b``, through
    modified Gram-Schmidt (twice) on the rows of ``A`` (``A^T = Q R``: ``w = Q^T z_u - R^-T b``,
    ``R lam = w``, ``z = z_u - Q w``), in plain floats: at most ``N`` vectors of ``N``, where
    NumPy's per-call cost would be most of the time. ``None`` where that is not the optimum of the
    same rows as inequalities (a multiplier below 0), or where the rows do not make a well-posed
    set: none, more than ``N``, a row near both bounds or without a constraint, or linearly
    dependent rows."""
    rows = np.flatnonzero(up | lo).tolist()
    N = len(z_u)
    k = len(rows)
    if not 0 < k <= N:
        return None
    zu = [float(x) for x in z_u]
    eps = float(np.finfo(np.float64).eps)
    A, b = [], []
    for i in rows:
        if up[i] and lo[i] or not nu[i] > 0:
            return None
        sg = 1.0 if up[i] else -1.0
        bi = (h[i] if up[i] else -l[i]) / nu[i]
        if not math.isfinite(bi):
            return None
        A.append([sg * float(x) for x in Ghat[i]])
        b.append(float(bi))
    scale = max(1.0, max(abs(x) for row in A for x in row))
    Q, R = [], [[0.0] * k for _ in range(k)]
    for i in range(k):
        v = list(A[i])
        for _ in range(2):
            for j in range(i):
                c = sum(qj * vj for qj, vj in zip(Q[j], v))
                R[j][i] += c
                v = [vj - c * qj for vj, qj in zip(v, Q[j])]
        r = math.sqrt(sum(x * x for x in v))
        if not r > dual_qp.DEP_FACTOR * eps * scale:
            return None
        R[i][i] = r
        Q.append([x / r for x in v])
    # w = R^-T (A z_u - b) = Q^T z_u - R^-T b: formed this way, A z_u - b's round-off is not
    # multiplied by the rows' condition number (nearly parallel rows at a vertex at 0), as in
    # dual_qp.solve's final projection z_u - Q (Q^T z_u) + Q R^-T b
    y = [0.0] * k
    for i in range(k):                      # R^T y = b (R^T lower triangular)
        y[i] = (b[i] - sum(R[j][i] * y[j] for j in range(i))) / R[i][i]
    w = [sum(q * z for q, z in zip(Q[i], zu)) - y[i] for i in range(k)]
    lam = [0.0] * k
    for i in reversed(range(k)):            # R lam = w
        lam[i] = (w[i] - sum(R[i][j] * lam[j] for j in range(i + 1, k))) / R[i][i]
    if any(x < 0 for x in lam):
        return None
    return np.array([zu[n] - sum(Q[i][n] * w[i] for i in range(k)) for n in range(N)])


def valve_duties(u_pwm: float, u_max: float = PWM_LIMIT) -> tuple[int, int]:
    """Map ``u`` in PWM counts to the two valves' 8-bit duties ``(valve1, valve2)``.

    ``u > 0`` extends through valve 1, ``u < 0`` retracts through valve 2 (the
    paper's section 2); the other valve is off. ``|u| * 255 / u_max`` is limited to
    ``[0, 255]`` and rounded to the nearest count (ties to even).

    Raises ValueError for a non-finite ``u_pwm`` or an ``u_max`` that is not finite and
    positive; the C's ``ngmpc_valve_duties`` (``ngmpc_valves.c``) returns
    ``NGMPC_VALVES_INVALID`` with both valves off for the same inputs.
    """
    u_pwm, u_max = float(u_pwm), float(u_max)
    if not math.isfinite(u_pwm):
        raise ValueError(f"u_pwm must be finite, got {u_pwm}")
    if not (math.isfinite(u_max) and u_max > 0):
        raise ValueError(f"u_max must be finite and > 0, got {u_max}")
    duty = int(round(min(PWM_LIMIT, abs(u_pwm) * PWM_LIMIT / u_max)))  # |u| * 255 may overflow to inf: 255
    return (duty, 0) if u_pwm > 0 else (0, duty)


def simulate_plant_loop(controller: RealtimeController, Ap, Bp, Cp, r_mm: float, steps: int,
                        y0_mm: float = 0.0, u0_pwm: float = 0.0):
    """Plain loop: the plant of eq. (2) in NumPy (float64) driven by ``controller``.

    The plant starts at rest at ``y0_mm`` with ``u0_pwm`` applied: the identified model in
    deviation from that point, ``y = y0 + Cp xp``, ``xp(k+1) = Ap xp + Bp (u - u0)``, ``xp(0) = 0``
    (the augmented model works on increments, so the offset is invisible to the observer); the
    controller is started with ``reset(y0_mm, u0_pwm)``. The defaults are the plain model from zero.
    Returns ``(y_mm, u_pwm)`` arrays of length ``steps`` (same semantics as the JAX rollout).
    """
    Ap = np.asarray(Ap, dtype=np.float64)
    Bp = np.asarray(Bp, dtype=np.float64).reshape(-1)
    Cp = np.asarray(Cp, dtype=np.float64).reshape(-1)
    y0, u0 = float(y0_mm), float(u0_pwm)
    controller.reset(y0, u0)
    xp = np.zeros(Ap.shape[0])
    ys, us = np.zeros(steps), np.zeros(steps)
    for t in range(steps):
        y = y0 + float(Cp @ xp)
        u = controller.step(y, r_mm)
        xp = Ap @ xp + Bp * (u - u0)
        ys[t], us[t] = y, u
    return ys, us
