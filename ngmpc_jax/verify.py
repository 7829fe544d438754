"""The checks of ``ngmpc verify`` on a gain file (NumPy only; no JAX).

:func:`check_document` runs, in order: schema and keys, checksum, signature, the primary
numbers' shapes and ranges, the embedded config, every derived number recomputed from the
primary ones (:mod:`ngmpc_jax.design_np`), certification with the project's floors
(:mod:`ngmpc_jax.limits`), and the replay of the test vectors through the generated C's
algorithm and through the piqp controller. ``docs/gain-file.md`` states each rule; the file
format itself is :mod:`ngmpc_jax.gainfile`.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math

import numpy as np

from . import design_np, dual_qp
from .gainfile import (ANTI_HUNTING_OFF, KEYS, KEYS_V1, KEYS_V2, MODERN, OPTIONAL, REPLAY_TOL, SCHEMA, SCHEMA_V1,
                       SCHEMA_V2, SIGNATURE_KEYS, START_KEYS, GainFileError, mac, checksum, counts, replay)
from .limits import MIN_KNL_MARGIN, MIN_SPECTRAL_RADIUS_MARGIN, PWM_LIMIT

__all__ = ["check_document", "MIN_SATURATED", "MIN_CONSTRAINED", "MIN_FAULTS", "MIN_SAMPLES"]

# What the test vectors must exercise (counted by the replay, not read from the file).
MIN_SATURATED = 10            # samples at u_max, and again at u_min
MIN_CONSTRAINED = 10          # samples where the constraints change the optimum
MIN_FAULTS = 1                # samples with an invalid measurement
MIN_SAMPLES = 1000


# ---------------------------------------------------------------------------------------------
# Field checks
# ---------------------------------------------------------------------------------------------


def _section(doc: dict, name: str, keys: dict) -> dict:
    sec = doc
    for part in name.split(".") if name else []:
        sec = sec[part]
    if not isinstance(sec, dict):
        raise GainFileError(f"{name} must be an object")
    optional = OPTIONAL.get(name, set()) if keys is not KEYS_V1 else set()
    missing = sorted(keys[name] - set(sec))
    unknown = sorted(set(sec) - keys[name] - optional)
    where = f"{name}." if name else ""
    if missing:
        raise GainFileError(f"missing key {where}{missing[0]}")
    if unknown:
        raise GainFileError(f"unknown key {where}{unknown[0]}")
    return sec


def _arr(field: str, v, shape) -> np.ndarray:
    if isinstance(v, bool) or not isinstance(v, (list, int, float)):
        raise GainFileError(f"{field} must be numbers, got {type(v).__name__}")
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise GainFileError(f"{field} must be numbers of shape {tuple(shape)}") from None
    if a.shape != tuple(shape):
        raise GainFileError(f"{field} must have shape {tuple(shape)}, got {a.shape}")
    if _has_bool(v):
        raise GainFileError(f"{field} must be numbers, not true/false")
    if not np.all(np.isfinite(a)):
        raise GainFileError(f"{field} must be finite")
    return a


def _has_bool(v) -> bool:
    if isinstance(v, bool):
        return True
    if isinstance(v, list):
        return any(_has_bool(x) for x in v)
    return False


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


def _same(field: str, got, want, rtol: float = 1e-9) -> None:
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    scale = 1.0 + float(np.max(np.abs(want))) if want.size else 1.0
    if got.shape != want.shape or not np.all(np.abs(got - want) <= rtol * scale):
        raise GainFileError(f"{field} does not follow from the file's plant and parameters "
                            "(recomputed by verify; the file was edited or is damaged)")


# ---------------------------------------------------------------------------------------------
# The whole check
# ---------------------------------------------------------------------------------------------


def check_document(doc, text: str | None = None, *, key: bytes | None = None) -> None:
    """Schema, keys, checksum, signature, numbers, recomputation, certification, replay.

    ``text`` (the file as read) is accepted for compatibility; the layout is not checked.
    """
    if not isinstance(doc, dict):
        raise GainFileError("the top level must be an object")
    schema = doc.get("schema")
    if schema not in (SCHEMA, SCHEMA_V2, SCHEMA_V1):
        raise GainFileError(f"schema must be {SCHEMA!r} (or {SCHEMA_V2!r}, {SCHEMA_V1!r}), got {schema!r}")
    keys = {SCHEMA: KEYS, SCHEMA_V2: KEYS_V2, SCHEMA_V1: KEYS_V1}[schema]
    for name in keys:
        _section(doc, name, keys)
    if not isinstance(doc["sha256"], str) or doc["sha256"] != checksum(doc):
        raise GainFileError("sha256 does not match the contents (the file was changed after export)")
    _check_signature(doc, key)
    p = _primaries(doc)
    if schema in MODERN:
        _check_config(doc, p)
    _check_derived(doc, p)
    _check_certification(doc, p)
    if doc["certification"]["certified"] is not True:
        raise GainFileError("certification.certified is false (exported with --force): not for the rig")
    _check_replay(doc, p)
    if schema in MODERN and "iteration_bound" in doc["mpc"]["qp"]:
        _check_iteration_bound(doc, p)


def _check_iteration_bound(doc: dict, p: dict) -> None:
    """``mpc.qp.iteration_bound``, recomputed (:mod:`ngmpc_jax.qp_bound`); at most ``max_iterations``."""
    from . import qp_bound

    b = doc["mpc"]["qp"]["iteration_bound"]
    if not isinstance(b, dict) or set(b) != qp_bound.KEYS:
        raise GainFileError(f"mpc.qp.iteration_bound must be an object of {', '.join(sorted(qp_bound.KEYS))}")
    for k_ in sorted(qp_bound.KEYS - {"method"}):
        _rule(isinstance(b[k_], int) and not isinstance(b[k_], bool) and b[k_] >= 0, f"mpc.qp.iteration_bound.{k_}",
              "an integer >= 0", b[k_])
    _rule(b["stress_samples"] == 0 if p["m"] == 1 else 1000 <= b["stress_samples"] <= 100_000,
          "mpc.qp.iteration_bound.stress_samples", "0 for n_constrained = 1, else in [1000, 100000]",
          b["stress_samples"])
    _rule(b["value"] <= p["max_iterations"], "mpc.qp.max_iterations",
          f">= mpc.qp.iteration_bound.value ({b['value']})", p["max_iterations"])
    if b["method"] in qp_bound.LEGACY_METHOD_TEXTS:
        return   # counted by the earlier search (docs/gain-file.md): read, not recomputed
    got = qp_bound.iteration_bound(doc, b["stress_samples"])
    for k_ in ("value", "test_vectors_max", "stress_max", "stress_cut"):
        if got[k_] != b[k_]:
            raise GainFileError(f"mpc.qp.iteration_bound.{k_} is {b[k_]}, recomputed {got[k_]}")


def _check_signature(doc: dict, key: bytes | None) -> None:
    sig = doc.get("signature")
    if sig is not None:
        if not isinstance(sig, dict) or set(sig) != SIGNATURE_KEYS or not all(isinstance(sig[k], str) for k in sig):
            raise GainFileError("signature must be {algorithm, key_id, value} (text)")
        if sig["algorithm"] != "hmac-sha256":
            raise GainFileError(f"signature.algorithm must be 'hmac-sha256', got {sig['algorithm']!r}")
    if key is None:
        return
    if sig is None:
        raise GainFileError("not signed, but --key was given: the file is not from a holder of that key")
    if not hmac.compare_digest(sig["value"], mac(doc, key)):
        raise GainFileError(f"signature does not match this key (key_id {hashlib.sha256(key).hexdigest()[:16]}, "
                            f"file signed with key_id {sig['key_id']})")


def _primaries(doc: dict) -> dict:
    """Shapes and ranges of the primary numbers; returns them as Python/NumPy values."""
    Ts = _num("sample_time_s", doc["sample_time_s"])
    _rule(0 < Ts <= 10.0, "sample_time_s", "in (0, 10] s", Ts)
    Ap_raw = doc["plant"]["Ap"]
    n = len(Ap_raw) if isinstance(Ap_raw, list) else 0
    _rule(1 <= n <= 20, "plant.Ap", "a square matrix of order 1 to 20", "?" if not n else f"{n} rows")
    Ap = _arr("plant.Ap", Ap_raw, (n, n))
    Bp = _arr("plant.Bp", doc["plant"]["Bp"], (n,))
    Cp = _arr("plant.Cp", doc["plant"]["Cp"], (n,))
    lg, mp, ob, ng = doc["laguerre"], doc["mpc"], doc["observer"], doc["nonlinear_gain"]
    N = _int("laguerre.N", lg["N"])
    _rule(1 <= N <= 20, "laguerre.N", "in [1, 20]", N)
    alpha = _num("laguerre.alpha", lg["alpha"])
    _rule(0 <= alpha < 1, "laguerre.alpha", "in [0, 1)", alpha)
    Np = _int("mpc.Np", mp["Np"])
    _rule(N <= Np <= 1000, "mpc.Np", f"in [laguerre.N ({N}), 1000]", Np)
    R = _num("mpc.R", mp["R"])
    _rule(R > 0, "mpc.R", "> 0", R)
    m = _int("mpc.n_constrained", mp["n_constrained"])
    _rule(1 <= m <= min(Np, 50), "mpc.n_constrained", f"in [1, {min(Np, 50)}]", m)
    u_min, u_max = _num("mpc.u_min", mp["u_min"]), _num("mpc.u_max", mp["u_max"])
    _rule(-PWM_LIMIT <= u_min <= 0 <= u_max <= PWM_LIMIT and u_min < u_max, "mpc.u_min",
          f"in [-{PWM_LIMIT:g}, 0] with mpc.u_max in [0, {PWM_LIMIT:g}] and u_min < u_max (the 8-bit PWM)",
          [u_min, u_max])
    rate = {}
    for k_, sign in (("du_min", -1), ("du_max", 1)):
        if mp[k_] is None:
            rate[k_] = None
            continue
        v = _num(f"mpc.{k_}", mp[k_])
        _rule(sign * v >= 0 and abs(v) <= 2 * PWM_LIMIT, f"mpc.{k_}", ">= 0" if sign > 0 else "<= 0", v)
        rate[k_] = v
    poles = _arr("observer.poles", ob["poles"], (n + 1,))
    _rule(bool(np.all(np.abs(poles) < 1)), "observer.poles", "inside the unit disk", ob["poles"])
    k = _num("nonlinear_gain.k", ng["k"])
    e_max = _num("nonlinear_gain.e_max", ng["e_max"])
    _rule(k >= 0, "nonlinear_gain.k", ">= 0", k)
    _rule(e_max > 0, "nonlinear_gain.e_max", "> 0", e_max)
    _rule(k * e_max <= 50, "nonlinear_gain.k", "<= 50 / e_max (cosh stays finite)", k)
    p = {"Ts": Ts, "Ap": Ap, "Bp": Bp, "Cp": Cp, "N": N, "alpha": alpha, "Np": Np, "R": R, "m": m, "u_min": u_min,
         "u_max": u_max, **rate, "poles": poles, "k": k, "e_max": e_max,
         "has_rate": rate["du_min"] is not None or rate["du_max"] is not None}
    p["anti_hunting"] = _anti_hunting(doc)
    if doc["schema"] in MODERN:
        sf = doc["safety"]
        vals = [_num(f"safety.{x}", sf[x]) for x in ("y_min_mm", "y_max_mm", "r_min_mm", "r_max_mm")]
        _rule(vals[0] < vals[1], "safety.y_min_mm", "< safety.y_max_mm", vals[0])
        _rule(vals[0] <= vals[2] < vals[3] <= vals[1], "safety.r_min_mm",
              "< safety.r_max_mm, both inside [y_min_mm, y_max_mm]", vals[2:])
        p["safety"] = vals
        q = mp["qp"]
        _rule(q["method"] == dual_qp.METHOD, "mpc.qp.method", repr(dual_qp.METHOD), q["method"])
        _rule(_num("mpc.qp.tol_factor", q["tol_factor"]) == dual_qp.TOL_FACTOR, "mpc.qp.tol_factor",
              f"{dual_qp.TOL_FACTOR!r} (the solver's constant)", q["tol_factor"])
        _rule(_num("mpc.qp.dep_factor", q["dep_factor"]) == dual_qp.DEP_FACTOR, "mpc.qp.dep_factor",
              f"{dual_qp.DEP_FACTOR!r} (the solver's constant)", q["dep_factor"])
        it = _int("mpc.qp.max_iterations", q["max_iterations"])
        _rule(1 <= it <= 1000, "mpc.qp.max_iterations", "in [1, 1000]", it)
        p["max_iterations"] = it
    else:
        p["safety"] = [-math.inf, math.inf, -math.inf, math.inf]
        if m != 1:
            raise GainFileError(f"mpc.n_constrained is {m} in an {SCHEMA_V1} file, whose QP algorithm is not exact on "
                                "near-degenerate problems: export it again with this version")
    return p


def _anti_hunting(doc: dict) -> dict:
    """Schema /3's ``anti_hunting`` (types and ranges); off for a file without it (/2, /1)."""
    if doc["schema"] != SCHEMA:
        return dict(ANTI_HUNTING_OFF)
    ah = doc["anti_hunting"]
    _rule(ah["deadband"] in ("off", "hold", "freeze"), "anti_hunting.deadband", "'off', 'hold' or 'freeze'",
          ah["deadband"])
    _rule(isinstance(ah["friction_comp"], bool), "anti_hunting.friction_comp", "true or false", ah["friction_comp"])
    d = _num("anti_hunting.deadband_mm", ah["deadband_mm"])
    c = _num("anti_hunting.u_comp_pwm", ah["u_comp_pwm"])
    _rule(0 <= d <= 50 and (d == 0 or ah["deadband"] != "off"), "anti_hunting.deadband_mm",
          "in [0, 50] mm, and 0 with deadband 'off'", d)
    _rule(0 <= c <= PWM_LIMIT and (c == 0 or ah["friction_comp"]), "anti_hunting.u_comp_pwm",
          f"in [0, {PWM_LIMIT:g}] PWM counts, and 0 without friction_comp", c)
    if not isinstance(ah["form"], str):
        raise GainFileError("anti_hunting.form must be text")
    return {"deadband": ah["deadband"], "deadband_mm": d, "friction_comp": ah["friction_comp"], "u_comp_pwm": c}


def _check_config(doc: dict, p: dict) -> None:
    """Schema /2 and /3: the primary numbers are those of the embedded config it was exported from."""
    cfg = doc["config"]
    if not isinstance(cfg, dict):
        raise GainFileError("config must be an object (the config the file was exported from)")
    if doc["provenance"]["config_sha256"] != hashlib.sha256(json.dumps(cfg, sort_keys=True).encode()).hexdigest():
        raise GainFileError("provenance.config_sha256 does not match config")
    ah_sec = cfg.get("anti_hunting") if isinstance(cfg.get("anti_hunting"), dict) else {}
    ah_cfg = {**ANTI_HUNTING_OFF, **{k: v for k, v in ah_sec.items() if k in ANTI_HUNTING_OFF}}
    for k_ in ANTI_HUNTING_OFF:
        a_, b_ = p["anti_hunting"][k_], ah_cfg[k_]
        if a_ != b_ or isinstance(a_, bool) != isinstance(b_, bool):
            raise GainFileError(f"anti_hunting.{k_} is not the value of the embedded config it was exported from")
    try:
        plant, mpc, obs, ng = cfg["plant"], cfg["mpc"], cfg["observer"], cfg["nonlinear_gain"]
        pairs = [("sample_time_s", p["Ts"], plant["Ts"]), ("plant.Ap", p["Ap"], plant["Ap"]),
                 ("plant.Bp", p["Bp"], plant["Bp"]), ("plant.Cp", p["Cp"], plant["Cp"]),
                 ("laguerre.N", p["N"], mpc["N"]), ("laguerre.alpha", p["alpha"], mpc["alpha"]),
                 ("mpc.Np", p["Np"], mpc["Np"]), ("mpc.R", p["R"], mpc["R"]),
                 ("mpc.n_constrained", p["m"], mpc["n_constrained"]), ("mpc.u_min", p["u_min"], mpc["u_min"]),
                 ("mpc.u_max", p["u_max"], mpc["u_max"]), ("observer.poles", p["poles"], obs["poles"]),
                 ("nonlinear_gain.k", p["k"], ng["k"]), ("nonlinear_gain.e_max", p["e_max"], ng["e_max"])]
        for k_ in ("du_min", "du_max"):
            if (p[k_] is None) != (mpc.get(k_) is None) or (p[k_] is not None and p[k_] != mpc[k_]):
                raise GainFileError(f"mpc.{k_} is not config.mpc.{k_}")
        stroke = float(plant["stroke_mm"])
        sf = cfg.get("safety", {})
        want = [sf.get("y_min_mm", -stroke), sf.get("y_max_mm", 2 * stroke), sf.get("r_min_mm", 0.0),
                sf.get("r_max_mm", stroke)]
        pairs += [(f"safety.{x}", v, w) for x, v, w in zip(("y_min_mm", "y_max_mm", "r_min_mm", "r_max_mm"),
                                                          p["safety"], want)]
        tun = cfg.get("tuning", {})
        c = doc["certification"]
        pairs += [("certification.spectral_radius_margin", c["spectral_radius_margin"],
                   tun.get("spectral_radius_margin", MIN_SPECTRAL_RADIUS_MARGIN)),
                  ("certification.knl_margin", c["knl_margin"], tun.get("knl_margin", MIN_KNL_MARGIN))]
        for field, got, want_ in pairs:
            if not np.array_equal(np.asarray(got, np.float64), np.asarray(want_, np.float64)):
                raise GainFileError(f"{field} is not the value of the embedded config it was exported from")
    except (KeyError, TypeError, ValueError):
        raise GainFileError("config lacks the plant, mpc, observer or nonlinear_gain values the file was made from") \
            from None


def _check_derived(doc: dict, p: dict) -> None:
    """Every derived number, recomputed from the primary ones (NumPy float64) and compared."""
    d = design_np.design(p["Ap"], p["Bp"], p["Cp"], alpha=p["alpha"], N=p["N"], Np=p["Np"], R=p["R"],
                         n_constrained=p["m"], has_rate_limits=p["has_rate"], poles=p["poles"])
    mp, q = doc["mpc"], doc["mpc"]["qp"]
    n, N, m = len(p["Ap"]), p["N"], p["m"]
    P = dual_qp.n_rows(m, p["has_rate"])
    checks = [("augmented.A", doc["augmented"]["A"], d["A"]), ("augmented.B", doc["augmented"]["B"], d["B"]),
              ("augmented.C", doc["augmented"]["C"], d["C"]), ("laguerre.Al", doc["laguerre"]["Al"], d["Al"]),
              ("laguerre.L0", doc["laguerre"]["L0"], d["L0"]), ("mpc.Omega", mp["Omega"], d["Omega"]),
              ("mpc.Psi", mp["Psi"], d["Psi"]), ("mpc.K_eta", mp["K_eta"], d["K_eta"]),
              ("mpc.K_mpc", mp["K_mpc"], d["K_mpc"]), ("mpc.M", mp["M"], d["M"]), ("mpc.Mdu", mp["Mdu"], d["Mdu"]),
              ("observer.K_obs", doc["observer"]["K_obs"], d["K_obs"]), ("mpc.qp.G", q["G"], d["G"])]
    if doc["schema"] in MODERN:
        checks += [("mpc.qp.T", q["T"], d["T"]), ("mpc.qp.Kz", q["Kz"], d["Kz"]), ("mpc.qp.Ghat", q["Ghat"], d["Ghat"]),
                   ("mpc.qp.nu", q["nu"], d["nu"]), ("mpc.qp.c", q["c"], d["c"])]
        it = dual_qp.default_iterations(m, N, p["has_rate"])
        _rule(p["max_iterations"] >= it, "mpc.qp.max_iterations", f">= {it} (the solver's bound for this shape)",
              p["max_iterations"])
    else:
        W = np.linalg.solve(d["Omega"], d["G"].T)
        checks += [("mpc.qp.W", q["W"], W), ("mpc.qp.H", q["H"], d["G"] @ W)]
    shapes = {"augmented.A": (n + 1, n + 1), "augmented.B": (n + 1,), "augmented.C": (n + 1,), "laguerre.Al": (N, N),
              "laguerre.L0": (N,), "mpc.Omega": (N, N), "mpc.Psi": (N, n + 1), "mpc.K_eta": (N, n + 1),
              "mpc.K_mpc": (n + 1,), "mpc.M": (m, N), "mpc.Mdu": (m, N), "observer.K_obs": (n + 1,),
              "mpc.qp.G": (P, N), "mpc.qp.T": (N, N), "mpc.qp.Kz": (N, n + 1), "mpc.qp.Ghat": (P, N),
              "mpc.qp.nu": (P,), "mpc.qp.c": (N,), "mpc.qp.W": (N, P), "mpc.qp.H": (P, P)}
    for field, got, want in checks:
        _same(field, _arr(field, got, shapes[field]), want)


def _check_certification(doc: dict, p: dict) -> None:
    """Certification from the recomputed design, with the file's margins (never below the floors)."""
    c = doc["certification"]
    for key in ("spectral_radius", "spectral_radius_limit", "k_nl_at_e_max", "knl_stability_bound", "knl_margin"):
        _num(f"certification.{key}", c[key])
    if doc["schema"] in MODERN:
        sr_margin = _num("certification.spectral_radius_margin", c["spectral_radius_margin"])
    else:
        sr_margin = 1.0 - _num("certification.spectral_radius_limit", c["spectral_radius_limit"])
    _rule(MIN_SPECTRAL_RADIUS_MARGIN <= sr_margin < 1, "certification.spectral_radius_margin",
          f"in [{MIN_SPECTRAL_RADIUS_MARGIN:g}, 1) (the project's floor)", sr_margin)
    _rule(MIN_KNL_MARGIN <= c["knl_margin"] <= 10, "certification.knl_margin",
          f"in [{MIN_KNL_MARGIN:g}, 10] (the project's floor)", c["knl_margin"])
    if abs(c["spectral_radius_limit"] - (1.0 - sr_margin)) > 1e-12:
        raise GainFileError("certification.spectral_radius_limit is not 1 - spectral_radius_margin")
    if c["montecarlo_failure_rate"] is not None:
        fr = _num("certification.montecarlo_failure_rate", c["montecarlo_failure_rate"])
        _rule(0 <= fr <= 1, "certification.montecarlo_failure_rate", "in [0, 1]", fr)
        _rule(isinstance(c["montecarlo_scenarios"], int) and not isinstance(c["montecarlo_scenarios"], bool)
              and c["montecarlo_scenarios"] >= 1, "certification.montecarlo_scenarios", "an integer >= 1",
              c["montecarlo_scenarios"])
    elif c["montecarlo_scenarios"] is not None:
        raise GainFileError("certification.montecarlo_scenarios must be null without a failure rate")
    if not isinstance(c["certified"], bool):
        raise GainFileError("certification.certified must be true or false")
    A, B, C = design_np.augment(p["Ap"], p["Bp"], p["Cp"])
    K_mpc = np.asarray(doc["mpc"]["K_mpc"], np.float64)
    K_obs = np.asarray(doc["observer"]["K_obs"], np.float64)
    rho = design_np.spectral_radius(design_np.closed_loop_matrix(p["Ap"], p["Bp"], p["Cp"], A, B, C, K_mpc, K_obs))
    if abs(rho - c["spectral_radius"]) > 1e-9:
        raise GainFileError(f"certification.spectral_radius {c['spectral_radius']} is not the loop's ({rho})")
    knl = math.cosh(p["k"] * p["e_max"])
    if abs(knl - c["k_nl_at_e_max"]) > 1e-9 * knl:
        raise GainFileError("certification.k_nl_at_e_max is not cosh(k e_max)")
    bound = design_np.knl_stability_bound(p["Ap"], p["Bp"], p["Cp"], A, B, C, K_mpc, K_obs, tol=1e-4)
    if not (abs(bound - c["knl_stability_bound"]) <= 2e-4 or (math.isinf(bound) and c["knl_stability_bound"] > 1e3)):
        raise GainFileError(f"certification.knl_stability_bound {c['knl_stability_bound']} is not the loop's ({bound:.6g})")
    ok = rho <= 1.0 - sr_margin and (1 + c["knl_margin"]) * knl < bound
    if c["certified"] and not ok:
        raise GainFileError("certification.certified is true but the margins are not met")
    if not c["certified"] and ok:
        raise GainFileError("certification.certified is false but the margins are met (the file was edited)")


def _check_replay(doc: dict, p: dict) -> None:
    tv = doc["test_vectors"]
    T = len(tv["u_pwm"]) if isinstance(tv["u_pwm"], list) else -1
    _rule(MIN_SAMPLES <= T <= 100_000, "test_vectors.u_pwm", f"a list of {MIN_SAMPLES} to 100000 samples", T)
    r = _arr("test_vectors.r_mm", tv["r_mm"], (T,))
    y = _arr("test_vectors.y_mm", tv["y_mm"], (T,))
    u_file = _arr("test_vectors.u_pwm", tv["u_pwm"], (T,))
    del r, y
    _check_starts(tv, T, p["safety"])
    if doc["schema"] == SCHEMA_V1:
        _replayed(doc, "piqp", u_file, "the real-time controller")
        sat = (np.sum(np.abs(u_file - p["u_max"]) <= REPLAY_TOL), np.sum(np.abs(u_file - p["u_min"]) <= REPLAY_TOL))
        _rule(max(sat) >= MIN_SATURATED, "test_vectors.u_pwm", f"a recording with >= {MIN_SATURATED} samples at a limit",
              int(max(sat)))
        return
    st_file = tv["status"]
    if not isinstance(st_file, list) or len(st_file) != T or not all(
            isinstance(s, int) and not isinstance(s, bool) and 0 <= s < 16 for s in st_file):
        raise GainFileError(f"test_vectors.status must be {T} integers in [0, 15]")
    u_c, st_c, con = _replayed(doc, "dual", u_file, "the generated C's algorithm with the file's numbers")
    if not np.array_equal(st_c, np.asarray(st_file)):
        i = int(np.argmax(st_c != np.asarray(st_file)))
        raise GainFileError(f"test_vectors.status[{i}] is {st_file[i]}, the controller's is {int(st_c[i])}")
    _replayed(doc, "piqp", u_file, "the real-time controller (piqp)")
    got = counts(doc["mpc"], u_c, st_c, con)
    for key, val in got.items():
        if tv[key] != val:
            raise GainFileError(f"test_vectors.{key} is {tv[key]!r}, the replay counts {val}")
    n_max = int(np.sum(np.abs(u_c - p["u_max"]) <= REPLAY_TOL))
    n_min = int(np.sum(np.abs(u_c - p["u_min"]) <= REPLAY_TOL))
    _rule(min(n_max, n_min) >= MIN_SATURATED, "test_vectors",
          f"a recording with >= {MIN_SATURATED} samples at u_max and at u_min", [n_max, n_min])
    _rule(got["constrained_samples"] >= MIN_CONSTRAINED, "test_vectors.constrained_samples",
          f">= {MIN_CONSTRAINED} (the recording must exercise the constraints)", got["constrained_samples"])
    _rule(got["fault_samples"] >= MIN_FAULTS, "test_vectors.fault_samples",
          f">= {MIN_FAULTS} (the recording must exercise an invalid measurement)", got["fault_samples"])


def _check_starts(tv: dict, T: int, safety) -> None:
    """``test_vectors.init_sample``, ``.y0_mm``, ``.u0_pwm`` (optional, all three or none): where
    the replay (re)starts the controller, and with which ``init(y0_mm, u0_pwm)``."""
    present = [k for k in START_KEYS if k in tv]
    if not present:
        # A file from before issue 18: one start at sample 0 with 0 mm and 0 counts, which is the
        # all-zero start it was recorded with only where 0 mm is a valid measurement.
        if not safety[0] <= 0.0 <= safety[1]:
            raise GainFileError("missing key test_vectors.init_sample (with y0_mm, u0_pwm): a file without the "
                                "test vectors' starts was recorded from 0 mm, outside safety.y_min_mm..y_max_mm "
                                "here, where init(0, 0) starts elsewhere: export it again")
        return
    if len(present) != len(START_KEYS):
        missing = next(k for k in START_KEYS if k not in tv)
        raise GainFileError(f"missing key test_vectors.{missing} (init_sample, y0_mm and u0_pwm go together)")
    ks = tv["init_sample"]
    _rule(isinstance(ks, list) and 1 <= len(ks) <= 100 and all(isinstance(k, int) and not isinstance(k, bool)
                                                              for k in ks),
          "test_vectors.init_sample", "a list of 1 to 100 integers", ks if not isinstance(ks, list) else len(ks))
    _rule(ks[0] == 0 and all(a < b for a, b in zip(ks, ks[1:])) and ks[-1] < T, "test_vectors.init_sample",
          f"increasing sample numbers from 0, each below {T}", ks[:10])
    for key in ("y0_mm", "u0_pwm"):
        _arr(f"test_vectors.{key}", tv[key], (len(ks),))


def _replayed(doc: dict, solver: str, u_file, who: str):
    """The replay by ``solver``, refused unless it reproduces ``u_pwm`` to :data:`REPLAY_TOL`."""
    u, st, con = replay(doc, solver)
    err = float(np.max(np.abs(u - u_file)))
    if not err <= REPLAY_TOL:
        raise GainFileError(f"test_vectors: {who} reproduces u_pwm only to {err:.3g} (must be {REPLAY_TOL:g})")
    return u, st, con
