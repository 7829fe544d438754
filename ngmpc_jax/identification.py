"""The paper's identification procedure (section 3), run on the physics plant.

1. Excite the plant open loop for ``samples`` (2000) samples of ``Ts`` (10 ms) with a
   continuous step signal: steps of random amplitude and length, whose sign is chosen when
   each step starts so that the rod stays inside the stroke (extend below ``low_mm``,
   retract above ``high_mm``, either way in between), with rests (``u = 0``) among them.
2. Fit an ARX model by linear least squares::

       y(k) + a1 y(k-1) + ... + a_na y(k-na) = b1 u(k-nk) + ... + b_nb u(k-nk-nb+1)

   (``na = 3``; the paper's eq. (1) is ``nb = 1``, ``nk = 3``), and write it in the
   controllable companion form of eq. (1): ``Ap`` with last row ``[-a3, -a2, -a1]``,
   ``Bp = e3``, ``Cp`` the numerator ``c0 + c1 z + c2 z^2`` as ``[c0, c1, c2]``.
3. Report the fit as MATLAB's ``compare`` does: the model *simulated* (not its one-step
   prediction) against the measured output, ``fit = 100 (1 - ||y - y_sim|| / ||y - mean(y)||)``
   (NRMSE, in %), with the initial state estimated to fit best (``compare``'s default,
   ``InitialCondition = 'e'``); the fit from a zero initial state (``'z'``) is reported too.
"""

from __future__ import annotations

from . import _x64  # noqa: F401  (float64 on)

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from .limits import PWM_LIMIT

from .physics import PhysicsPlant, physics_init, physics_output, physics_step

__all__ = ["Excitation", "excite", "fit_arx", "arx_companion", "simulate_arx", "estimated_initial_response",
           "nrmse_fit", "pole_list", "Identified", "identify", "identified_config", "dropped_families", "write_outputs",
           "summary_line"]


@dataclasses.dataclass(frozen=True)
class Excitation:
    samples: int = 2000
    seed: int = 0
    amplitude: tuple[float, float] = (70.0, PWM_LIMIT)   # PWM counts
    length_s: tuple[float, float] = (0.15, 0.6)
    rest_probability: float = 0.2
    low_mm: float = 50.0
    high_mm: float = 150.0

    @classmethod
    def for_stroke(cls, stroke_mm: float, **kw) -> "Excitation":
        """The excitation reversing at a quarter and three quarters of the stroke (50 and 150 mm
        for the paper's 200 mm)."""
        return cls(low_mm=0.25 * stroke_mm, high_mm=0.75 * stroke_mm, **kw)


def excite(pp: PhysicsPlant, ex: Excitation = Excitation()):
    """``(u, y)``, each ``(samples,)``: the step signal and the rod position (mm) it produced.

    ``y[k]`` is measured at sample ``k``, before ``u[k]`` is applied (``y[0]`` at rest).
    """
    rng = np.random.default_rng(np.random.SeedSequence([ex.seed, 9]))
    n = ex.samples
    amp = jnp.asarray(rng.uniform(*ex.amplitude, n))
    length = jnp.asarray(np.maximum(1, np.round(rng.uniform(*ex.length_s, n) / pp.Ts)).astype(np.int32))
    coin = jnp.asarray(rng.uniform(size=n))
    rest = jnp.asarray(rng.uniform(size=n) < ex.rest_probability)

    u, y = _excite_scan(pp, amp, length, coin, rest, float(ex.low_mm), float(ex.high_mm))
    return np.asarray(u, np.float64), np.asarray(y, np.float64)


@functools.partial(jax.jit, static_argnames=("low_mm", "high_mm"))
def _excite_scan(pp: PhysicsPlant, amp, length, coin, rest, low_mm: float, high_mm: float):
    def body(carry, k):
        s, u, left = carry
        y = physics_output(s)
        new = left <= 0
        sign = jnp.where(y < low_mm, 1.0, jnp.where(y > high_mm, -1.0, jnp.where(coin[k] < 0.5, 1.0, -1.0)))
        u = jnp.where(new, jnp.where(rest[k], 0.0, sign * amp[k]), u)
        left = jnp.where(new, length[k], left) - 1
        return (physics_step(pp, s, u), u, left), (u, y)

    init = (physics_init(pp), jnp.zeros(()), jnp.zeros((), jnp.int32))
    return jax.lax.scan(body, init, jnp.arange(amp.shape[0]))[1]


def fit_arx(u, y, na: int = 3, nb: int = 1, nk: int = 3):
    """Least-squares ARX coefficients ``(a (na,), b (nb,))`` (module docstring)."""
    u = np.asarray(u, np.float64)
    y = np.asarray(y, np.float64)
    k0 = max(na, nk + nb - 1)
    rows = [-y[k0 - i: len(y) - i] for i in range(1, na + 1)]
    rows += [u[k0 - nk - j: len(u) - nk - j] for j in range(nb)]
    Phi = np.stack(rows, axis=1)
    theta, *_ = np.linalg.lstsq(Phi, y[k0:], rcond=None)
    return theta[:na], theta[na:]


def arx_companion(a, b, nk: int = 3):
    """``(Ap, Bp, Cp)`` of eq. (1) for the ARX model ``(a, b, nk)`` with ``na = 3``."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    n = a.size
    if nk < 1 or nk + b.size - 1 > n:
        raise ValueError(f"need 1 <= nk and nk + nb - 1 <= na ({n}), got nk={nk}, nb={b.size}")
    Ap = np.eye(n, k=1)
    Ap[-1] = -a[::-1]
    Bp = np.zeros(n)
    Bp[-1] = 1.0
    # b_j u(k - nk - j + 1) <-> b_j z^(n - nk - j + 1) / a(z): coefficient of z^i is Cp[i]
    Cp = np.zeros(n)
    for j, bj in enumerate(b):
        Cp[n - nk - j] = bj
    return Ap, Bp, Cp


def simulate_arx(a, b, nk: int, u):
    """The ARX model simulated from rest (zero initial conditions) under ``u``."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    u = np.asarray(u, np.float64)
    y = np.zeros_like(u)
    for k in range(len(u)):
        acc = 0.0
        for i in range(1, a.size + 1):
            if k - i >= 0:
                acc -= a[i - 1] * y[k - i]
        for j in range(b.size):
            if k - nk - j >= 0:
                acc += b[j] * u[k - nk - j]
        y[k] = acc
    return y


def estimated_initial_response(Ap, Cp, y, y_zero):
    """The simulation ``y_zero`` (from rest) plus the free response ``Cp Ap^k x0`` of the initial
    state ``x0`` that fits ``y`` best in least squares (``compare``'s ``InitialCondition = 'e'``)."""
    Ap = np.asarray(Ap, np.float64)
    Cp = np.asarray(Cp, np.float64).reshape(-1)
    O = np.empty((len(y), Ap.shape[0]))
    row = Cp.copy()
    for k in range(len(y)):
        O[k] = row
        row = row @ Ap
    x0, *_ = np.linalg.lstsq(O, np.asarray(y, np.float64) - y_zero, rcond=None)
    return y_zero + O @ x0


def nrmse_fit(y, y_sim) -> float:
    """MATLAB ``compare``'s fit in %: ``100 (1 - ||y - y_sim|| / ||y - mean(y)||)``."""
    y = np.asarray(y, np.float64)
    return float(100.0 * (1.0 - np.linalg.norm(y - y_sim) / np.linalg.norm(y - y.mean())))


def pole_list(Ap) -> list:
    """The eigenvalues of ``Ap`` by modulus, JSON-ready: a real pole as a float, a complex one as
    ``[re, im]``."""
    poles = sorted(np.linalg.eigvals(np.asarray(Ap, np.float64)), key=lambda p: (abs(p), p.imag))
    return [float(p.real) if abs(p.imag) < 1e-12 else [float(p.real), float(p.imag)] for p in poles]


@dataclasses.dataclass
class Identified:
    Ap: np.ndarray
    Bp: np.ndarray
    Cp: np.ndarray
    a: np.ndarray
    b: np.ndarray
    nk: int
    fit_pct: float           # estimated initial state (compare's default)
    fit_pct_zero_ic: float   # from rest
    poles: np.ndarray
    u: np.ndarray
    y: np.ndarray
    y_sim: np.ndarray

    def summary(self) -> dict:
        poles = pole_list(self.Ap)
        return {"fit_pct": self.fit_pct, "fit_pct_zero_initial_state": self.fit_pct_zero_ic, "a": self.a.tolist(), "b": self.b.tolist(), "na": int(self.a.size),
                "nb": int(self.b.size), "nk": int(self.nk),
                "poles": poles,
                "dominant_pole": float(np.max(np.abs(np.linalg.eigvals(self.Ap)))), "Ap": self.Ap.tolist(), "Bp": self.Bp.tolist(),
                "Cp": self.Cp.tolist(), "samples": int(self.u.size)}


def identify(pp: PhysicsPlant, ex: Excitation = Excitation(), nb: int = 1, nk: int = 3) -> Identified:
    """Excite, fit ARX(3), realise as eq. (1) and score it (module docstring)."""
    u, y = excite(pp, ex)
    if not np.all(np.isfinite(y)):
        from .config import ConfigError

        raise ConfigError("physics_plant: the simulation went non-finite during the excitation; the sub-step is too "
                          f"long for these parameters (raise physics_plant.substeps, now {pp.substeps})")
    a, b = fit_arx(u, y, 3, nb, nk)
    y_zero = simulate_arx(a, b, nk, u)
    Ap, Bp, Cp = arx_companion(a, b, nk)
    y_sim = estimated_initial_response(Ap, Cp, y, y_zero)
    return Identified(Ap, Bp, Cp, a, b, nk, nrmse_fit(y, y_sim), nrmse_fit(y, y_zero), np.linalg.eigvals(Ap), u, y,
                      y_sim)


# ---------------------------------------------------------------------------------------------
# What `ngmpc identify` writes
# ---------------------------------------------------------------------------------------------


def dropped_families(cfg) -> list[str]:
    """The perturbation families of ``cfg`` that act on the ARX plant only, which
    :func:`identified_config` leaves out (the identified config simulates the physics plant)."""
    from .config import LINEAR_ONLY_FAMILIES, config_to_dict

    if cfg.plant.kind == "physics":
        return []
    return [k for k in LINEAR_ONLY_FAMILIES if k in config_to_dict(cfg).get("perturbations", {})]


def identified_config(cfg, idf: Identified):
    """``cfg`` with ``[plant]`` replaced by the identified model (``kind = "physics"``), less the
    perturbation families that act on the ARX plant only (:func:`dropped_families`: from an ARX
    config such as configs/paper.toml); it must make a valid design (ConfigError otherwise)."""
    from .config import ConfigError, config_to_dict, parse_config

    raw = config_to_dict(cfg)
    raw["plant"].update(Ap=idf.Ap.tolist(), Bp=idf.Bp.tolist(), Cp=idf.Cp.tolist(), kind="physics")
    for k in dropped_families(cfg):
        del raw["perturbations"][k]
    try:
        return parse_config(raw, cfg.source)
    except ConfigError as exc:
        raise ConfigError(f"the identified model is not usable: {exc}") from None


def write_outputs(folder, cfg, idf: Identified, *, seed: int, samples: int) -> None:
    """``identified.toml``, ``identification.json``, ``identification.csv``, ``identification.png``."""
    from pathlib import Path

    from .config import config_like_source
    from .io import write_json
    from .plotting import plot_identification

    folder = Path(folder)
    summary = {**idf.summary(), "config": cfg.source, "seed": seed}
    header = (f"# ARX(3) identified by `ngmpc identify {cfg.source}` (seed {seed}, {samples} samples):\n"
              f"# fit {idf.fit_pct:.2f} % (NRMSE of the simulated model, initial state estimated; from rest "
              f"{idf.fit_pct_zero_ic:.2f} %), dominant pole {summary['dominant_pole']:.5f}.\n"
              "# [plant] is the identified model (the controller's design model); plant.kind = 'physics' simulates\n"
              "# the physics plant of [physics_plant] in closed loop.\n")
    gone = dropped_families(cfg)
    if gone:
        header += (f"# Left out of [perturbations] (they act on the ARX plant only): {', '.join(gone)}.\n")
    (folder / "identified.toml").write_text(config_like_source(identified_config(cfg, idf), header))
    write_json(folder / "identification.json", summary)
    rows = ["k,time_s,u_pwm,y_mm,y_sim_mm"] + [f"{k},{k * cfg.plant.Ts:.6g},{u!r},{y!r},{ys!r}" for k, (u, y, ys) in
                                           enumerate(zip(idf.u.tolist(), idf.y.tolist(), idf.y_sim.tolist()))]
    (folder / "identification.csv").write_text("\n".join(rows) + "\n")
    plot_identification(folder / "identification.png", cfg.plant.Ts, idf.u, idf.y, idf.y_sim,
                        f"ARX(3) identified on the physics plant: fit {idf.fit_pct:.1f} %")


def summary_line(idf: Identified, out_dir: str, *, nb: int, nk: int, samples: int) -> str:
    poles = ", ".join(f"{p:.4f}" if isinstance(p, float) else f"{p[0]:.4f}{p[1]:+.4f}j" for p in idf.summary()["poles"])
    return (f"identified ARX(3) (nb={nb}, nk={nk}) on {samples} samples: fit {idf.fit_pct:.2f} % "
            f"(from rest {idf.fit_pct_zero_ic:.2f} %), poles {poles}; wrote {out_dir}/identified.toml, "
            "identification.json, identification.csv, identification.png")
