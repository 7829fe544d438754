"""Export (issue 6): gain file, generated C and MATLAB, verification.

References: the JAX rollout, the NumPy + piqp real-time controller, an independent
controller written from docs/gain-file.md alone (QP by enumerating active sets), gcc with
the issue's flags, and tampering by hand.
"""

import ctypes
import itertools
import json
import re
import subprocess
import sys

import numpy as np
import pytest

import ngmpc_jax as ng
from ngmpc_jax.codegen import c_header, c_source, matlab_script
from ngmpc_jax.config import ConfigError, load_config
from ngmpc_jax.export import gain_document
from ngmpc_jax.gainfile import GainFileError, check_document, controller_from_document, dumps, load

from .conftest import PAPER, ROOT

CFLAGS = ["-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic"]
CASES = {
    "m1": [],
    "m3_rate": ["mpc.n_constrained=3", "mpc.du_min=-40.0", "mpc.du_max=40.0"],
}


def _export(tmp_path, overrides):
    cfg = load_config(PAPER, overrides)
    doc = json.loads(dumps(gain_document(cfg, ng.params_from_config(cfg), version=ng.__version__)))
    d = tmp_path
    text = dumps({k: v for k, v in doc.items() if k != "sha256"})
    (d / "gains.json").write_text(text)
    (d / "ngmpc_controller.h").write_text(c_header(doc))
    (d / "ngmpc_controller.c").write_text(c_source(doc))
    (d / "ngmpc_gains.m").write_text(matlab_script(doc))
    return cfg, doc, d


class CController:
    """The generated C, built as a shared library and called through ctypes."""

    def __init__(self, folder, na):
        lib = folder / "libngmpc.so"
        subprocess.run(["gcc", *CFLAGS, "-fPIC", "-shared", "ngmpc_controller.c", "-o", str(lib), "-lm"],
                       cwd=folder, check=True, capture_output=True)
        self.lib = ctypes.CDLL(str(lib))
        self.lib.ngmpc_step.restype = ctypes.c_double
        self.lib.ngmpc_step.argtypes = [ctypes.c_void_p, ctypes.c_double, ctypes.c_double]
        self.state = (ctypes.c_double * (na + 1))()
        self.lib.ngmpc_init(ctypes.byref(self.state))

    def step(self, y, r):
        return self.lib.ngmpc_step(ctypes.byref(self.state), y, r)


@pytest.fixture(scope="module", params=list(CASES))
def exported(request, tmp_path_factory):
    return _export(tmp_path_factory.mktemp(request.param), CASES[request.param])


def test_c_compiles_with_the_issue_flags_from_the_folder_alone(exported, tmp_path):
    _, _, d = exported
    for f in ("ngmpc_controller.c", "ngmpc_controller.h"):
        (tmp_path / f).write_text((d / f).read_text())
    p = subprocess.run(["gcc", *CFLAGS, "-c", "ngmpc_controller.c", "-o", "x.o"], cwd=tmp_path,
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert "malloc" not in (d / "ngmpc_controller.c").read_text()


def test_c_reproduces_the_test_vectors(exported):
    cfg, doc, d = exported
    c = CController(d, len(doc["augmented"]["A"]))
    tv = doc["test_vectors"]
    u = np.array([c.step(y, r) for y, r in zip(tv["y_mm"], tv["r_mm"])])
    assert tv["constrained_samples"] > 0
    np.testing.assert_allclose(u, tv["u_pwm"], rtol=0, atol=1e-9)


def _closed_loop(ctl, Ap, Bp, Cp, refs, noise):
    """A fresh closed loop: nominal plant, a reference schedule and measurement noise."""
    xp = np.zeros(Ap.shape[0])
    ys, us = [], []
    for k, r in enumerate(refs):
        y = float(Cp @ xp) + noise[k]
        u = ctl.step(y, r)
        xp = Ap @ xp + Bp * u
        ys.append(y)
        us.append(u)
    return np.array(ys), np.array(us)


def test_c_matches_the_realtime_controller_and_the_jax_loop_on_a_fresh_loop(exported):
    cfg, doc, d = exported
    Ap, Bp, Cp = (np.asarray(doc["plant"][k]) for k in ("Ap", "Bp", "Cp"))
    refs = np.concatenate([np.full(500, 120.0), np.full(500, 20.0), np.full(500, 180.0)])
    noise = np.random.default_rng(3).normal(0, 0.01, refs.size)
    c = CController(d, len(doc["augmented"]["A"]))
    ys, uc = _closed_loop(c, Ap, Bp, Cp, refs, noise)
    rt = controller_from_document(doc)
    ur = np.array([rt.step(y, r) for y, r in zip(ys, refs)])
    np.testing.assert_allclose(uc, ur, rtol=0, atol=1e-9)
    assert np.sum(np.abs(np.abs(uc) - 255) < 1e-9) > 50  # the limits were active
    # and the JAX rollout of a step (no noise) against the C loop
    c2 = CController(d, len(doc["augmented"]["A"]))
    _, uc2 = _closed_loop(c2, Ap, Bp, Cp, np.full(1500, 70.0), np.zeros(1500))
    res = ng.rollout(ng.params_from_config(cfg), np.array([70.0]), ng.plant_from_config(cfg.plant),
                     static=ng.static_from_config(cfg), steps=1500, Ts=cfg.plant.Ts, trajectories=True)
    np.testing.assert_allclose(uc2, np.asarray(res.us[0]), rtol=0, atol=1e-9)


def test_round_trip_and_verify(exported):
    _, doc, d = exported
    back = load(d / "gains.json")
    assert back == doc
    rt = controller_from_document(back)
    tv = back["test_vectors"]
    u = np.array([rt.step(y, r) for y, r in zip(tv["y_mm"], tv["r_mm"])])
    np.testing.assert_allclose(u, tv["u_pwm"], rtol=0, atol=1e-9)
    p = subprocess.run([sys.executable, "-m", "ngmpc_jax.cli", "verify", str(d / "gains.json")],
                       capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 0 and "OK" in p.stdout, p.stderr


def test_one_digit_change_anywhere_is_rejected(exported):
    _, _, d = exported
    text = (d / "gains.json").read_text()
    digits = [m.start() for m in re.finditer(r"[0-9]", text)]
    rng = np.random.default_rng(0)
    for pos in rng.choice(digits, 60, replace=False):
        new = str((int(text[pos]) + 1 + int(rng.integers(0, 9))) % 10)
        bad = text[:pos] + new + text[pos + 1:]
        try:
            doc = json.loads(bad)
        except json.JSONDecodeError:
            continue  # e.g. a leading zero: not JSON any more, rejected by load() too
        with pytest.raises(GainFileError):
            check_document(doc, bad)


def _independent_controller(doc):
    """Written from docs/gain-file.md alone: observer, nonlinear gain, and the QP solved by
    enumerating active sets (every subset of at most N rows, each bound side), keeping the
    feasible KKT point with correctly signed multipliers."""
    A = np.array(doc["augmented"]["A"])
    B = np.array(doc["augmented"]["B"])
    Ko = np.array(doc["observer"]["K_obs"])
    mp = doc["mpc"]
    Om, Psi, L0 = np.array(mp["Omega"]), np.array(mp["Psi"]), np.array(doc["laguerre"]["L0"])
    M, Mdu = np.array(mp["M"]), np.array(mp["Mdu"])
    k, e_max = doc["nonlinear_gain"]["k"], doc["nonlinear_gain"]["e_max"]
    u_min, u_max = mp["u_min"], mp["u_max"]
    du_min = -np.inf if mp["du_min"] is None else mp["du_min"]
    du_max = np.inf if mp["du_max"] is None else mp["du_max"]
    rate = mp["du_min"] is not None or mp["du_max"] is not None
    N = Om.shape[0]
    state = {"x": np.zeros(A.shape[0]), "u": 0.0}

    def step(y, r):
        x, up = state["x"], state["u"]
        e = x[-1] - r
        xs = x.copy()
        xs[-1] = np.cosh(k * np.clip(e, -e_max, e_max)) * e
        q = Psi @ xs
        rows = [(M[i], u_min - up, u_max - up) for i in range(len(M))]
        if rate:
            rows += [(Mdu[i], du_min, du_max) for i in range(len(Mdu))]
        cons = [(g, 1.0, hi) for g, lo, hi in rows if np.isfinite(hi)] + \
               [(-g, 1.0, -lo) for g, lo, hi in rows if np.isfinite(lo)]
        Gm = np.array([c[0] for c in cons])
        hv = np.array([c[2] for c in cons])
        best = None
        for size in range(0, N + 1):
            for S in itertools.combinations(range(len(cons)), size):
                S = list(S)
                K = np.zeros((N + size, N + size))
                K[:N, :N] = Om
                if size:
                    K[:N, N:] = Gm[S].T
                    K[N:, :N] = Gm[S]
                try:
                    z = np.linalg.solve(K, np.concatenate([-q, hv[S]]))
                except np.linalg.LinAlgError:
                    continue
                eta, lam = z[:N], z[N:]
                if np.all(lam >= -1e-9) and np.all(Gm @ eta <= hv + 1e-9):
                    best = eta
                    break
            if best is not None:
                break
        du = float(L0 @ best)
        u = up + du
        state["x"] = A @ x + B * du + Ko * (y - x[-1])
        state["u"] = u
        return u

    return step


def test_independent_implementation_reproduces_the_test_vectors(exported):
    _, doc, _ = exported
    step = _independent_controller(doc)
    tv = doc["test_vectors"]
    u = np.array([step(y, r) for y, r in zip(tv["y_mm"], tv["r_mm"])])
    np.testing.assert_allclose(u, tv["u_pwm"], rtol=0, atol=1e-9)


def test_matlab_script_holds_the_same_numbers(exported):
    _, doc, d = exported
    text = (d / "ngmpc_gains.m").read_text()

    def field(name):
        m = re.search(rf"^ngmpc\.{name} = \[(.*?)\];$", text, re.M)
        return np.array([[float(v) for v in row.split()] for row in m.group(1).split(";")])

    np.testing.assert_array_equal(field("Omega"), np.array(doc["mpc"]["Omega"]))
    np.testing.assert_array_equal(field("K_obs").ravel(), np.array(doc["observer"]["K_obs"]))
    np.testing.assert_array_equal(field("A"), np.array(doc["augmented"]["A"]))
    assert f"ngmpc.sha256 = '{doc['sha256']}';" in text


# ----------------------------------------------------------------------------------------
# Rejections: one line, exit 2, nothing written
# ----------------------------------------------------------------------------------------


def _doc_text(exported):
    return (exported[2] / "gains.json").read_text()


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.update(schema="ngmpc-gains/2"), "schema must be 'ngmpc-gains/1'"),
    (lambda d: d["mpc"].pop("Omega"), "missing key mpc.Omega"),
    (lambda d: d["observer"].update(extra=1), "unknown key observer.extra"),
    (lambda d: d["nonlinear_gain"].update(k=float("nan")), "non-finite number NaN"),
])
def test_verify_rejects(exported, tmp_path, edit, message):
    doc = json.loads(_doc_text(exported))
    edit(doc)
    doc.pop("sha256")
    body = {k: v for k, v in doc.items()}
    text = json.dumps({**body, "sha256": "0" * 64}, sort_keys=True, indent=1, allow_nan=True)
    f = tmp_path / "gains.json"
    f.write_text(text)
    p = subprocess.run([sys.executable, "-m", "ngmpc_jax.cli", "verify", str(f)], capture_output=True, text=True,
                       cwd=ROOT)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], p.stderr


def test_verify_rejects_truncated_and_tampered(exported, tmp_path):
    text = _doc_text(exported)
    for name, bad, message in (("trunc", text[: len(text) // 2], "not valid JSON"),
                               ("value", text.replace('"k": ', '"k": 1', 1), "sha256 does not match"),
                               ("space", text.replace("\n", "\n ", 1), "canonical layout")):
        f = tmp_path / f"{name}.json"
        f.write_text(bad)
        p = subprocess.run([sys.executable, "-m", "ngmpc_jax.cli", "verify", str(f)], capture_output=True,
                           text=True, cwd=ROOT)
        assert p.returncode == 2 and message in p.stderr and len(p.stderr.strip().splitlines()) == 1, (name, p.stderr)


def test_export_refuses_uncertified_unless_forced(tmp_path):
    out = tmp_path / "out"
    args = [sys.executable, "-m", "ngmpc_jax.cli", "export", str(PAPER), "--set", "nonlinear_gain.k=20", "--out", str(out)]
    p = subprocess.run(args, capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 2 and not out.exists()
    assert len(p.stderr.strip().splitlines()) == 1 and "not certified" in p.stderr and "--force" in p.stderr
    p = subprocess.run(args + ["--force"], capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    doc = json.loads((out / "gains.json").read_text())
    assert doc["certification"]["certified"] is False
    v = subprocess.run([sys.executable, "-m", "ngmpc_jax.cli", "verify", str(out / "gains.json")],
                       capture_output=True, text=True, cwd=ROOT)
    assert v.returncode == 2 and "certified is false" in v.stderr


def test_export_records_the_montecarlo_failure_rate(tmp_path):
    out = tmp_path / "out"
    p = subprocess.run([sys.executable, "-m", "ngmpc_jax.cli", "export", str(PAPER), "--montecarlo", "20",
                        "--set", "experiment.duration_s=3", "--out", str(out)], capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    c = json.loads((out / "gains.json").read_text())["certification"]
    assert c["montecarlo_scenarios"] == 20 and 0 <= c["montecarlo_failure_rate"] <= 1


def test_gain_document_refuses_in_the_library(paper_cfg):
    with pytest.raises(ConfigError, match="not certified"):
        gain_document(paper_cfg, ng.params_from_config(paper_cfg)._replace(k=np.asarray(20.0)))
