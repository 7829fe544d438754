"""The gain file ``gains.json`` (schema ``ngmpc-gains/1``): canonical form, checksum, checks.

NumPy only (no JAX): the process on the rig that loads a gain file needs neither JAX
nor this project's design code. ``docs/gain-file.md`` documents every key.

Canonical form and checksum
    ``sha256`` is the SHA-256 (lowercase hex) of the UTF-8 bytes of
    ``json.dumps(doc_without_sha256, sort_keys=True, separators=(",", ":"),
    ensure_ascii=True, allow_nan=False)``: keys sorted, no whitespace, numbers as
    Python writes them (the shortest decimal that reads back to the same double).
    The file itself is the same document, with ``sha256``, written as
    ``json.dumps(doc, sort_keys=True, indent=1, ensure_ascii=True, allow_nan=False)``
    plus a newline. :func:`check_document` requires both: the checksum (any change of
    a value) and the layout (any change of the text, even one that parses to the same
    double, such as a 17th significant digit).
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np

from .config import ConfigError

__all__ = ["SCHEMA", "GainFileError", "canonical_bytes", "checksum", "dumps", "load", "check_document",
           "KEYS", "controller_from_document", "replay"]

SCHEMA = "ngmpc-gains/1"


class GainFileError(ConfigError):
    """A gain file that must not be used; the message is one line naming the key."""


# Required keys of every section (exactly these; nothing else).
KEYS = {
    "": {"schema", "sample_time_s", "units", "plant", "augmented", "laguerre", "mpc", "observer",
         "nonlinear_gain", "certification", "provenance", "test_vectors", "sha256"},
    "units": {"y", "r", "u", "du", "time"},
    "plant": {"Ap", "Bp", "Cp"},
    "augmented": {"A", "B", "C"},
    "laguerre": {"alpha", "N", "Al", "L0"},
    "mpc": {"Np", "R", "Omega", "Psi", "K_mpc", "K_eta", "n_constrained", "M", "Mdu", "u_min", "u_max",
            "du_min", "du_max", "qp"},
    "mpc.qp": {"method", "max_iterations", "tolerance", "G", "W", "H"},
    "observer": {"poles", "K_obs", "form"},
    "nonlinear_gain": {"k", "e_max", "form"},
    "certification": {"spectral_radius", "spectral_radius_limit", "k_nl_at_e_max", "knl_stability_bound",
                      "knl_margin", "montecarlo_failure_rate", "montecarlo_scenarios", "certified"},
    "provenance": {"package_version", "config_source", "config_sha256", "created"},
    "test_vectors": {"r_mm", "y_mm", "u_pwm", "constrained_samples"},
}


def canonical_bytes(doc: dict) -> bytes:
    body = {k: v for k, v in doc.items() if k != "sha256"}
    return json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False).encode()


def checksum(doc: dict) -> str:
    return hashlib.sha256(canonical_bytes(doc)).hexdigest()


def dumps(doc: dict) -> str:
    """The file's text: ``doc`` with its checksum, in the canonical layout."""
    doc = {**doc, "sha256": checksum(doc)}
    return json.dumps(doc, sort_keys=True, indent=1, ensure_ascii=True, allow_nan=False) + "\n"


def _reject_constant(name):
    raise GainFileError(f"non-finite number {name} (NaN and infinities are not allowed)")


def load(path) -> dict:
    """Read and fully check a gain file (:func:`check_document`); returns the document."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise GainFileError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise GainFileError(f"{path}: cannot read ({exc})") from None
    try:
        doc = json.loads(text, parse_constant=_reject_constant)
    except GainFileError as exc:
        raise GainFileError(f"{path}: {exc}") from None
    except json.JSONDecodeError as exc:
        raise GainFileError(f"{path}: not valid JSON (truncated?): {exc.msg} at line {exc.lineno}") from None
    try:
        check_document(doc, text)
    except GainFileError as exc:
        raise GainFileError(f"{path}: {exc}") from None
    return doc


def _section(doc: dict, name: str) -> dict:
    sec = doc
    for part in name.split(".") if name else []:
        sec = sec[part]
    if not isinstance(sec, dict):
        raise GainFileError(f"{name} must be an object")
    missing = sorted(KEYS[name] - set(sec))
    unknown = sorted(set(sec) - KEYS[name])
    where = f"{name}." if name else ""
    if missing:
        raise GainFileError(f"missing key {where}{missing[0]}")
    if unknown:
        raise GainFileError(f"unknown key {where}{unknown[0]}")
    return sec


def _arr(field: str, v, shape) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise GainFileError(f"{field} must be numbers, got {type(v).__name__}") from None
    if isinstance(v, bool) or a.dtype == object:
        raise GainFileError(f"{field} must be numbers")
    if a.shape != tuple(shape):
        raise GainFileError(f"{field} must have shape {tuple(shape)}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise GainFileError(f"{field} must be finite")
    return a


def _num(field: str, v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise GainFileError(f"{field} must be a finite number, got {v!r}")
    return float(v)


def _int(field: str, v) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise GainFileError(f"{field} must be an integer, got {v!r}")
    return v


def _rule(ok: bool, field: str, rule: str, v) -> None:
    if not ok:
        raise GainFileError(f"{field} must be {rule}, got {v!r}")


def check_document(doc, text: str | None = None) -> None:
    """Schema, keys, checksum, layout, shapes, ranges, consistency, certification, replay."""
    if not isinstance(doc, dict):
        raise GainFileError("the top level must be an object")
    if doc.get("schema") != SCHEMA:
        raise GainFileError(f"schema must be {SCHEMA!r}, got {doc.get('schema')!r}")
    for name in KEYS:
        _section(doc, name)
    if not isinstance(doc["sha256"], str) or doc["sha256"] != checksum(doc):
        raise GainFileError("sha256 does not match the contents (the file was changed after export)")
    if text is not None and text != dumps({k: v for k, v in doc.items() if k != "sha256"}):
        raise GainFileError("not in the canonical layout (the text was changed after export)")
    _check_numbers(doc)
    _check_consistency(doc)
    c = doc["certification"]
    if c["certified"] is not True:
        raise GainFileError("certification.certified is false (exported with --force): not for the rig")
    err = replay(doc)
    if not err <= 1e-9:
        raise GainFileError(f"test_vectors: the real-time controller reproduces u_pwm only to {err:.3g} "
                            "(must be 1e-9)")


def _check_numbers(doc: dict) -> None:
    Ts = _num("sample_time_s", doc["sample_time_s"])
    _rule(Ts > 0, "sample_time_s", "> 0", Ts)
    n = len(doc["plant"]["Ap"]) if isinstance(doc["plant"]["Ap"], list) else 0
    _rule(n >= 1, "plant.Ap", "a non-empty square matrix", doc["plant"]["Ap"])
    na = n + 1
    _arr("plant.Ap", doc["plant"]["Ap"], (n, n))
    _arr("plant.Bp", doc["plant"]["Bp"], (n,))
    _arr("plant.Cp", doc["plant"]["Cp"], (n,))
    _arr("augmented.A", doc["augmented"]["A"], (na, na))
    _arr("augmented.B", doc["augmented"]["B"], (na,))
    _arr("augmented.C", doc["augmented"]["C"], (na,))
    lg, mp, ob, ng = doc["laguerre"], doc["mpc"], doc["observer"], doc["nonlinear_gain"]
    N = _int("laguerre.N", lg["N"])
    _rule(N >= 1, "laguerre.N", ">= 1", N)
    a = _num("laguerre.alpha", lg["alpha"])
    _rule(0 <= a < 1, "laguerre.alpha", "in [0, 1)", a)
    _arr("laguerre.Al", lg["Al"], (N, N))
    _arr("laguerre.L0", lg["L0"], (N,))
    Np = _int("mpc.Np", mp["Np"])
    _rule(Np >= N, "mpc.Np", f">= laguerre.N ({N})", Np)
    R = _num("mpc.R", mp["R"])
    _rule(R > 0, "mpc.R", "> 0", R)
    m = _int("mpc.n_constrained", mp["n_constrained"])
    _rule(1 <= m <= Np, "mpc.n_constrained", f"in [1, {Np}]", m)
    Om = _arr("mpc.Omega", mp["Omega"], (N, N))
    if not np.allclose(Om, Om.T, rtol=1e-12, atol=0) or np.min(np.linalg.eigvalsh(0.5 * (Om + Om.T))) <= 0:
        raise GainFileError("mpc.Omega must be symmetric positive definite")
    _arr("mpc.Psi", mp["Psi"], (N, na))
    _arr("mpc.K_mpc", mp["K_mpc"], (na,))
    _arr("mpc.K_eta", mp["K_eta"], (N, na))
    _arr("mpc.M", mp["M"], (m, N))
    _arr("mpc.Mdu", mp["Mdu"], (m, N))
    u_min, u_max = _num("mpc.u_min", mp["u_min"]), _num("mpc.u_max", mp["u_max"])
    _rule(u_min <= 0 <= u_max and u_min < u_max, "mpc.u_min", "<= 0 <= mpc.u_max and < mpc.u_max", u_min)
    for key, sign in (("du_min", -1), ("du_max", 1)):
        if mp[key] is not None:
            v = _num(f"mpc.{key}", mp[key])
            _rule(sign * v >= 0, f"mpc.{key}", ">= 0" if sign > 0 else "<= 0", v)
    q = mp["qp"]
    _rule(q["method"] == "primal-active-set", "mpc.qp.method", "'primal-active-set'", q["method"])
    it = _int("mpc.qp.max_iterations", q["max_iterations"])
    _rule(it >= 1, "mpc.qp.max_iterations", ">= 1", it)
    tol = _num("mpc.qp.tolerance", q["tolerance"])
    _rule(0 < tol < 1e-3, "mpc.qp.tolerance", "in (0, 1e-3)", tol)
    P = m + (m - 1 if (mp["du_min"] is not None or mp["du_max"] is not None) else 0)
    _arr("mpc.qp.G", q["G"], (P, N))
    _arr("mpc.qp.W", q["W"], (N, P))
    _arr("mpc.qp.H", q["H"], (P, P))
    poles = _arr("observer.poles", ob["poles"], (na,))
    _rule(bool(np.all(np.abs(poles) < 1)), "observer.poles", "inside the unit disk", ob["poles"])
    _arr("observer.K_obs", ob["K_obs"], (na,))
    k, e_max = _num("nonlinear_gain.k", ng["k"]), _num("nonlinear_gain.e_max", ng["e_max"])
    _rule(k >= 0, "nonlinear_gain.k", ">= 0", k)
    _rule(e_max > 0, "nonlinear_gain.e_max", "> 0", e_max)
    c = doc["certification"]
    for key in ("spectral_radius", "spectral_radius_limit", "k_nl_at_e_max", "knl_stability_bound", "knl_margin"):
        _num(f"certification.{key}", c[key])
    if c["montecarlo_failure_rate"] is not None:
        fr = _num("certification.montecarlo_failure_rate", c["montecarlo_failure_rate"])
        _rule(0 <= fr <= 1, "certification.montecarlo_failure_rate", "in [0, 1]", fr)
    if not isinstance(c["certified"], bool):
        raise GainFileError("certification.certified must be true or false")
    tv = doc["test_vectors"]
    T = len(tv["u_pwm"]) if isinstance(tv["u_pwm"], list) else -1
    _rule(T >= 1000, "test_vectors.u_pwm", "a list of at least 1000 samples", T)
    for key in ("r_mm", "y_mm", "u_pwm"):
        _arr(f"test_vectors.{key}", tv[key], (T,))
    _int("test_vectors.constrained_samples", tv["constrained_samples"])


def _check_consistency(doc: dict) -> None:
    """The stored design agrees with itself: recomputed in NumPy from the file's own numbers."""
    A, B, C = (np.asarray(doc["augmented"][k], np.float64) for k in ("A", "B", "C"))
    mp, ob = doc["mpc"], doc["observer"]
    Om, Psi, L0 = (np.asarray(x, np.float64) for x in (mp["Omega"], mp["Psi"], doc["laguerre"]["L0"]))
    K_eta = np.linalg.solve(Om, Psi)
    if not np.allclose(np.asarray(mp["K_eta"]), K_eta, rtol=1e-9, atol=1e-12):
        raise GainFileError("mpc.K_eta does not equal Omega^-1 Psi")
    if not np.allclose(np.asarray(mp["K_mpc"]), L0 @ K_eta, rtol=1e-9, atol=1e-12):
        raise GainFileError("mpc.K_mpc does not equal L0^T Omega^-1 Psi")
    # Characteristic polynomials, not eigenvalues: clustered poles (0.01, 0.0105, ...) make
    # eigenvalues ill-conditioned, their polynomial's coefficients are not.
    got = np.poly(A - np.outer(np.asarray(ob["K_obs"]), C))
    want = np.poly(np.asarray(ob["poles"], np.float64))
    if not np.allclose(got, want, rtol=0, atol=1e-9):
        raise GainFileError("observer.K_obs does not place observer.poles")
    c = doc["certification"]
    rho = spectral_radius(doc)
    if abs(rho - c["spectral_radius"]) > 1e-9:
        raise GainFileError(f"certification.spectral_radius {c['spectral_radius']} does not match the loop ({rho})")
    if c["certified"] and not (rho <= c["spectral_radius_limit"]
                               and (1 + c["knl_margin"]) * c["k_nl_at_e_max"] < c["knl_stability_bound"]):
        raise GainFileError("certification.certified is true but the margins are not met")
    knl = math.cosh(doc["nonlinear_gain"]["k"] * doc["nonlinear_gain"]["e_max"])
    if abs(knl - c["k_nl_at_e_max"]) > 1e-9 * knl:
        raise GainFileError("certification.k_nl_at_e_max does not equal cosh(k e_max)")


def spectral_radius(doc: dict, g: float = 1.0) -> float:
    """Spectral radius of the nominal loop (plant, observer, law with ``k_nl = g``), NumPy."""
    Ap = np.asarray(doc["plant"]["Ap"], np.float64)
    Bp = np.asarray(doc["plant"]["Bp"], np.float64)
    Cp = np.asarray(doc["plant"]["Cp"], np.float64)
    A, B, C = (np.asarray(doc["augmented"][k], np.float64) for k in ("A", "B", "C"))
    K = np.asarray(doc["mpc"]["K_mpc"], np.float64).copy()
    K[-1] *= g
    Ko = np.asarray(doc["observer"]["K_obs"], np.float64)
    n, na = Ap.shape[0], A.shape[0]
    Z = np.zeros((n + na + 1, n + na + 1))
    du_row = np.concatenate([np.zeros(n), -K, [0.0]])
    u_row = du_row.copy()
    u_row[-1] = 1.0
    Z[:n, :n] = Ap
    Z[:n] += np.outer(Bp, u_row)
    Z[n:n + na, :n] = np.outer(Ko, Cp)
    Z[n:n + na, n:n + na] = A - np.outer(Ko, C)
    Z[n:n + na] += np.outer(B, du_row)
    Z[-1] = u_row
    return float(np.max(np.abs(np.linalg.eigvals(Z))))


def controller_from_document(doc: dict):
    """The NumPy + piqp :class:`~ngmpc_jax.realtime.RealtimeController` of a gain file."""
    from .realtime import RealtimeController

    mp = doc["mpc"]
    gains = {"A": doc["augmented"]["A"], "B": doc["augmented"]["B"], "L0": doc["laguerre"]["L0"],
             "Omega": mp["Omega"], "Psi": mp["Psi"], "K_obs": doc["observer"]["K_obs"], "M": mp["M"], "Mdu": mp["Mdu"]}
    return RealtimeController(gains, k=doc["nonlinear_gain"]["k"], e_max=doc["nonlinear_gain"]["e_max"],
                              u_min=mp["u_min"], u_max=mp["u_max"], du_min=mp["du_min"], du_max=mp["du_max"])


def replay(doc: dict) -> float:
    """Max ``|u - u_pwm|`` of the real-time controller driven by the test vectors' ``y`` and ``r``."""
    ctl = controller_from_document(doc)
    tv = doc["test_vectors"]
    err = 0.0
    for r, y, u in zip(tv["r_mm"], tv["y_mm"], tv["u_pwm"]):
        err = max(err, abs(ctl.step(y, r) - u))
    return err
