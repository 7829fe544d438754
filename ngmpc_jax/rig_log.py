"""Identification from a log measured on the rig (``ngmpc identify CONFIG --data LOG.csv``).

The log is a CSV with a header and (at least) a time, an input and an output column
(default ``time_s``, ``u_pwm``, ``y_mm``), recorded open loop as the paper's section 3 did:
a step sequence on the valves, the rod inside its stroke. :func:`read_log` checks it and
names the row and column of anything it cannot use; :func:`identify_log` fits the same
ARX model as :func:`ngmpc_jax.identification.identify` on the first ``train`` share of the
samples and reports the fit on both parts (the rest is validation the fit never saw), and
estimates from the data what the perturbation families need:

* the sample time: the median time step (the log must be uniformly sampled: every step
  within 1 % of the median, so a gap or a dropped sample is an error, not a silent fit);
* the measurement noise: white noise of standard deviation ``s`` gives the k-th difference
  of the output a variance ``C(2k, k) s^2``, while the rod's smooth motion shrinks with every
  difference; so ``s`` is estimated as the smallest, over k = 3..6, of the robust
  (median absolute deviation) spread of ``diff(y, k)`` over ``sqrt(C(2k, k))``, noise and
  quantisation together, as the rollout's noise model adds them. It is an upper estimate
  (the valves' switching leaves some motion in the high differences: 17 % high on the
  physics plant's log in the tests). Where that spread is zero (a rod at rest, noise below
  the encoder step), the encoder's own ``q / sqrt(12)``, else the ARX one-step residual
  over ``sqrt(1 + |a|^2)`` (white output noise enters through the current and the three
  lagged outputs);
* the encoder step: the output's quantum, when every sample is an integer multiple of the
  smallest step between distinct values (within 5 % of it); ``None`` when the values are not
  quantised (noise added after the encoder, or a finer encoder than the data shows).

Warnings (returned, printed by the CLI): the dominant pole on or outside the unit circle,
the rod on an end stop, and the input saturated, each for how much of the log.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path

import numpy as np

from .config import ConfigError
from .identification import (arx_companion, estimated_initial_response, fit_arx, nrmse_fit, pole_list,
                             simulate_arx)
from .limits import PWM_LIMIT
from .logs import LogError   # one error for every log the rig gives (a ConfigError: exit 2)

__all__ = ["LogError", "read_log", "identify_log", "LogIdentified", "DEFAULT_COLUMNS", "MIN_SAMPLES",
           "UNIFORM_TOL"]

DEFAULT_COLUMNS = ("time_s", "u_pwm", "y_mm")
MIN_SAMPLES = 100        # fit and validation both need a few dozen samples per coefficient
UNIFORM_TOL = 0.01       # every time step within 1 % of the median
MAX_LOG_BYTES = 512 * 1024 * 1024


def read_log(path, columns=DEFAULT_COLUMNS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(t, u, y)`` float64 from the CSV at ``path`` (module docstring), or :class:`LogError`."""
    path = Path(path)
    names = tuple(columns)
    if len(names) != 3 or len(set(names)) != 3 or not all(names):
        raise LogError(f"--columns: expected three distinct names TIME,INPUT,OUTPUT, got {','.join(names)!r}")
    try:
        if path.stat().st_size > MAX_LOG_BYTES:
            raise LogError(f"{path}: larger than {MAX_LOG_BYTES // 2**20} MiB")
        with open(path, newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))
    except FileNotFoundError:
        raise LogError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise LogError(f"{path}: is a directory, expected a CSV file") from None
    except UnicodeDecodeError:
        raise LogError(f"{path}: not a text CSV file (not UTF-8)") from None
    except (OSError, csv.Error) as exc:
        raise LogError(f"{path}: cannot read: {exc}") from None
    if not rows:
        raise LogError(f"{path}: empty")
    header = [h.strip() for h in rows[0]]
    idx = []
    for name in names:
        if name not in header:
            raise LogError(f"{path}: no column {name!r} (columns: {', '.join(header) or 'none'}; "
                           "choose them with --columns TIME,INPUT,OUTPUT)")
        idx.append(header.index(name))
    data = np.empty((len(rows) - 1, 3))
    for r, row in enumerate(rows[1:], start=2):
        for c, (j, name) in enumerate(zip(idx, names)):
            if j >= len(row):
                raise LogError(f"{path} row {r}: no value in column {name!r} ({len(row)} fields)")
            text = row[j].strip()
            try:
                v = float(text)
            except ValueError:
                raise LogError(f"{path} row {r} column {name!r}: {text[:40]!r} is not a number") from None
            if not math.isfinite(v):
                raise LogError(f"{path} row {r} column {name!r}: {text[:40]!r} is not finite")
            data[r - 2, c] = v
    t, u, y = data.T.copy()
    if t.size < MIN_SAMPLES:
        raise LogError(f"{path}: {t.size} samples; identification needs at least {MIN_SAMPLES} "
                       "(fit and validation)")
    dt = np.diff(t)
    bad = np.nonzero(dt <= 0)[0]
    if bad.size:
        r = int(bad[0]) + 3
        raise LogError(f"{path} row {r} column {names[0]!r}: time does not increase "
                       f"({t[bad[0]]:g} then {t[bad[0] + 1]:g})")
    Ts = float(np.median(dt))
    off = np.nonzero(np.abs(dt - Ts) > UNIFORM_TOL * Ts)[0]
    if off.size:
        r = int(off[0]) + 3
        raise LogError(f"{path} row {r} column {names[0]!r}: time step {dt[off[0]]:.6g} s differs from the median "
                       f"{Ts:.6g} s by more than {100 * UNIFORM_TOL:g} % (non-uniform sampling or a gap: "
                       "resample or cut the log)")
    if np.ptp(u) == 0.0:
        raise LogError(f"{path} column {names[1]!r}: the input is constant ({u[0]:g}): nothing to identify")
    if np.ptp(y) == 0.0:
        raise LogError(f"{path} column {names[2]!r}: the output is constant ({y[0]:g}): the rod never moved")
    return t, u, y


@dataclasses.dataclass
class LogIdentified:
    Ap: np.ndarray
    Bp: np.ndarray
    Cp: np.ndarray
    a: np.ndarray
    b: np.ndarray
    nk: int
    Ts: float
    n_train: int
    fit_train_pct: float          # simulated on the training part, initial state estimated
    fit_validation_pct: float     # simulated on the held-out rest, its own initial state estimated
    noise_std_mm: float
    noise_from: str               # which estimate (module docstring)
    encoder_mm: float | None
    warnings: list
    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    y_sim: np.ndarray             # training and validation simulations, joined

    @property
    def dominant_pole(self) -> float:
        return float(np.max(np.abs(np.linalg.eigvals(self.Ap))))

    def summary(self) -> dict:
        return {"source": "log", "Ts": self.Ts, "samples": int(self.t.size), "train_samples": self.n_train,
                "validation_samples": int(self.t.size - self.n_train), "fit_train_pct": self.fit_train_pct,
                "fit_validation_pct": self.fit_validation_pct, "a": self.a.tolist(), "b": self.b.tolist(),
                "na": int(self.a.size), "nb": int(self.b.size), "nk": int(self.nk),
                "poles": pole_list(self.Ap),
                "dominant_pole": self.dominant_pole, "Ap": self.Ap.tolist(), "Bp": self.Bp.tolist(),
                "Cp": self.Cp.tolist(), "noise_std_mm": self.noise_std_mm, "noise_from": self.noise_from, "encoder_mm": self.encoder_mm,
                "warnings": list(self.warnings)}


def _simulate(a, b, nk, Ap, Cp, u, y) -> np.ndarray:
    return estimated_initial_response(Ap, Cp, y, simulate_arx(a, b, nk, u))


def encoder_step(y) -> float | None:
    """The quantum of ``y`` (module docstring), or None."""
    v = np.unique(np.asarray(y, np.float64))
    if v.size < 3:
        return None
    q = float(np.min(np.diff(v)))
    if q <= 0:
        return None
    k = v / q
    if np.max(np.abs(k - np.round(k))) > 0.05:
        return None
    return q


def difference_noise(y) -> float:
    """The noise estimate from high differences of ``y`` (module docstring); 0 if none is seen."""
    y = np.asarray(y, np.float64)
    est = [1.4826 * float(np.median(np.abs(np.diff(y, k)))) / math.sqrt(math.comb(2 * k, k)) for k in range(3, 7)]
    return min(est)


def identify_log(t, u, y, *, nb: int = 1, nk: int = 3, train: float = 0.7, stroke_mm: float | None = None,
                 u_limit: float = PWM_LIMIT) -> LogIdentified:
    """Fit ARX(3) on the first ``train`` share, validate on the rest (module docstring)."""
    t, u, y = (np.asarray(x, np.float64) for x in (t, u, y))
    if not 0.3 <= train <= 0.9:
        raise LogError(f"--train must be in [0.3, 0.9], got {train:g}")
    n = t.size
    n_train = int(round(train * n))
    if min(n_train, n - n_train) < MIN_SAMPLES // 2:
        raise LogError(f"the log's {n} samples leave fewer than {MIN_SAMPLES // 2} for the fit or the validation "
                       f"(--train {train:g})")
    ut, yt = u[:n_train], y[:n_train]
    if np.ptp(ut) == 0.0:
        raise LogError(f"the input is constant over the fitted first {100 * train:g} % of the log")
    a, b = fit_arx(ut, yt, 3, nb, nk)
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise LogError("the least-squares fit is not finite (the log does not excite the model)")
    Ap, Bp, Cp = arx_companion(a, b, nk)
    sim_t = _simulate(a, b, nk, Ap, Cp, ut, yt)
    sim_v = _simulate(a, b, nk, Ap, Cp, u[n_train:], y[n_train:])

    k0 = max(3, nk + nb - 1)
    pred = -sum(a[i - 1] * yt[k0 - i:n_train - i] for i in range(1, 4))
    pred = pred + sum(b[j] * ut[k0 - nk - j:n_train - nk - j] for j in range(nb))
    resid = yt[k0:] - pred
    q = encoder_step(y)
    noise, noise_from = difference_noise(y), "output's high differences"
    if noise == 0.0 and q is not None:
        noise, noise_from = q / math.sqrt(12.0), "encoder step"
    elif noise == 0.0:
        noise, noise_from = float(np.std(resid) / math.sqrt(1.0 + float(np.dot(a, a)))), "fit residual"

    warnings = []
    rho = float(np.max(np.abs(np.linalg.eigvals(Ap))))
    if rho >= 1.0:
        warnings.append(f"the identified dominant pole has modulus {rho:.5f}, on or outside the unit circle (an "
                        "integrating cylinder often identifies so; check the design with `ngmpc design`)")
    if stroke_mm is not None:
        stop = float(np.mean((y <= 0.5) | (y >= stroke_mm - 0.5)))
        if stop > 0.02:
            warnings.append(f"the rod is within 0.5 mm of an end stop for {100 * stop:.1f} % of the log: the fit sees "
                            "the stop, not the cylinder (keep the excitation inside the stroke)")
    sat = float(np.mean(np.abs(u) >= u_limit))
    if sat > 0.05:
        warnings.append(f"the input is at +-{u_limit:g} for {100 * sat:.1f} % of the log: saturated samples carry "
                        "no information on the gain beyond the limit")
    return LogIdentified(Ap, Bp, Cp, a, b, nk, float(np.median(np.diff(t))), n_train, nrmse_fit(yt, sim_t),
                         nrmse_fit(y[n_train:], sim_v), noise, noise_from, q, warnings, t, u, y,
                         np.concatenate([sim_t, sim_v]))


def identified_config(cfg, idf: LogIdentified):
    """``cfg`` with ``[plant]`` the identified model and its sample time, and the measured noise
    and encoder step as fixed ``[perturbations]`` values (ConfigError if unusable)."""
    from .config import replace

    edits = {"plant.Ap": idf.Ap.tolist(), "plant.Bp": idf.Bp.tolist(), "plant.Cp": idf.Cp.tolist(),
             "plant.Ts": idf.Ts, "perturbations.noise_std_mm": idf.noise_std_mm}
    if idf.encoder_mm is not None:
        edits["perturbations.encoder_mm"] = idf.encoder_mm
    try:
        return replace(cfg, edits)
    except ConfigError as exc:
        raise ConfigError(f"the identified model is not usable: {exc}") from None


def write_outputs(folder, cfg, idf: LogIdentified, log_path: str) -> None:
    """``identified.toml``, ``identification.json``, ``identification.csv``, ``identification.png``."""
    import tomli_w

    from .config import config_to_dict
    from .io import write_json
    from .plotting import plot_identification

    folder = Path(folder)
    s = idf.summary()
    raw = config_to_dict(identified_config(cfg, idf))
    enc = f"{idf.encoder_mm:.6g} mm" if idf.encoder_mm is not None else "not seen in the data (kept from the config)"
    header = (f"# ARX(3) identified by `ngmpc identify {cfg.source} --data {log_path}` ({idf.t.size} samples, "
              f"Ts {idf.Ts:.6g} s):\n"
              f"# fit {idf.fit_train_pct:.2f} % on the first {idf.n_train} samples, {idf.fit_validation_pct:.2f} % on "
              f"the {idf.t.size - idf.n_train} held out; dominant pole {s['dominant_pole']:.5f}.\n"
              f"# [perturbations] noise_std_mm {idf.noise_std_mm:.4g} mm (estimated from the {idf.noise_from}) and "
              f"encoder_mm {enc}.\n")
    (folder / "identified.toml").write_text(header + tomli_w.dumps(raw))
    write_json(folder / "identification.json", {**s, "config": cfg.source, "log": str(log_path)})
    rows = ["k,time_s,u_pwm,y_mm,y_sim_mm,part"] + [
        f"{k},{t!r},{u!r},{y!r},{ys!r},{'fit' if k < idf.n_train else 'validation'}"
        for k, (t, u, y, ys) in enumerate(zip(idf.t.tolist(), idf.u.tolist(), idf.y.tolist(), idf.y_sim.tolist()))]
    (folder / "identification.csv").write_text("\n".join(rows) + "\n")
    plot_identification(folder / "identification.png", idf.Ts, idf.u, idf.y, idf.y_sim,
                        f"ARX(3) from {Path(log_path).name}: fit {idf.fit_train_pct:.1f} %, validation "
                        f"{idf.fit_validation_pct:.1f} % (from sample {idf.n_train})")


def summary_line(idf: LogIdentified, out_dir: str) -> str:
    enc = f"{idf.encoder_mm:.4g} mm" if idf.encoder_mm is not None else "not seen"
    return (f"identified ARX(3) (nb={idf.b.size}, nk={idf.nk}) from the log: {idf.t.size} samples at Ts "
            f"{idf.Ts:.6g} s, fit {idf.fit_train_pct:.2f} % (first {idf.n_train}), validation "
            f"{idf.fit_validation_pct:.2f} %, dominant pole {idf.dominant_pole:.5f}, noise {idf.noise_std_mm:.3g} mm, "
            f"encoder {enc}; wrote {out_dir}/identified.toml, identification.json, identification.csv, "
            "identification.png")
