"""The export bundle as a user gets it: ``make test`` from a fresh folder (the C harness in double and
float), the C valve mapping against the Python one, the QP's measured iteration bound against the C,
the MATLAB/Octave controller under GNU Octave.

References: the gain file's test vectors (the JAX loop), ``ngmpc_jax.realtime.valve_duties``, the
NumPy dual active-set search (``ngmpc_jax.dual_qp``) and forgery by hand.
"""

import copy
import ctypes
import json
import math
import re
import shutil
import subprocess

import numpy as np
import pytest

import ngmpc_jax as ng
from ngmpc_jax import dual_qp, qp_bound
from ngmpc_jax.codegen import SINGLE_TOLERANCE
from ngmpc_jax.config import load_config
from ngmpc_jax.export import gain_document, write_bundle
from ngmpc_jax.gainfile import GainFileError, check_document, dumps
from ngmpc_jax.realtime import valve_duties

from .conftest import PAPER

CASES = {
    "m1": [],
    "m5": ["mpc.n_constrained=5"],
    "m9_rate": ["mpc.n_constrained=9", "mpc.alpha=0.02", "mpc.du_min=-60.0", "mpc.du_max=90.0"],
}
STRICT = "-std=c99 -O2 -Wall -Wextra -pedantic -Werror"


@pytest.fixture(scope="module", params=list(CASES))
def bundle(request, tmp_path_factory):
    cfg = load_config(PAPER, CASES[request.param])
    text = dumps(gain_document(cfg, ng.params_from_config(cfg), version=ng.__version__))
    doc = json.loads(text)
    d = tmp_path_factory.mktemp(request.param)
    write_bundle(d, doc, text)
    return doc, d


def _fresh_copy(src, dst):
    for f in src.iterdir():
        shutil.copy(f, dst / f.name)
    return dst


def _harness_report(out: str) -> list[dict]:
    """The two harness reports of ``make test``: worst error, status line, max iterations, bound, times."""
    reps = []
    for block in out.split("ngmpc harness, ")[1:]:
        reps.append({
            "single": block.startswith("single"),
            "worst": float(re.search(r"worst \|u - u_ref\|\s+(\S+)", block).group(1)),
            "status_ok": "status bits        all" in block,
            "duties_bad": int(re.search(r"valve duties\s+(\d+) of", block).group(1)),
            "its": int(re.search(r"QP iterations\s+max (\d+)", block).group(1)),
            "bound": int(re.search(r"measured bound (\d+)", block).group(1)),
            "times": [float(x) for x in re.search(r"p50 (\S+)\s+p99\.9 (\S+)\s+max (\S+)", block).groups()],
            "ok": re.search(r"^OK$", block, re.M) is not None,
        })
    return reps


def test_make_test_from_a_fresh_folder_passes_in_double_and_float(bundle, tmp_path):
    doc, d = bundle
    fresh = _fresh_copy(d, tmp_path)
    p = subprocess.run(["make", "test", f"CFLAGS={STRICT}"], cwd=fresh, capture_output=True, text=True)
    assert p.returncode == 0, p.stdout + p.stderr
    reps = _harness_report(p.stdout)
    assert [r["single"] for r in reps] == [False, True]
    bound = doc["mpc"]["qp"]["iteration_bound"]["value"]
    for r in reps:
        assert r["ok"] and r["status_ok"] and r["duties_bad"] == 0, p.stdout
        assert r["worst"] <= (SINGLE_TOLERANCE if r["single"] else 1e-9), p.stdout
        assert r["bound"] == bound and r["its"] <= bound, p.stdout
        assert 0 < r["times"][0] <= r["times"][1] <= r["times"][2]
    if doc["mpc"]["n_constrained"] > 1:
        assert reps[0]["its"] >= 1
    for target, exe in (("double", "ngmpc_harness"), ("float", "ngmpc_harness_float")):
        subprocess.run(["make", "clean"], cwd=fresh, check=True, capture_output=True)
        subprocess.run(["make", target], cwd=fresh, check=True, capture_output=True)
        assert (fresh / exe).exists() and len(list(fresh.glob("ngmpc_harness*"))) == 1


def test_the_harness_fails_on_a_wrong_test_vector(bundle, tmp_path):
    _, d = bundle
    fresh = _fresh_copy(d, tmp_path)
    h = (fresh / "ngmpc_test_vectors.h").read_text()
    i = h.index("NGMPC_TV_U[NGMPC_TV_N] = {") + len("NGMPC_TV_U[NGMPC_TV_N] = {\n    ")
    j = h.index(",", i)
    (fresh / "ngmpc_test_vectors.h").write_text(h[:i] + repr(float(h[i:j]) + 1e-6) + h[j:])
    p = subprocess.run(["make", "-s", "double"], cwd=fresh, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    run = subprocess.run(["./ngmpc_harness", "2"], cwd=fresh, capture_output=True, text=True)
    assert run.returncode == 1 and run.stdout.rstrip().endswith("FAIL") and "at sample 0" in run.stdout


# ----------------------------------------------------------------------------------------
# ngmpc_valve_duties against ngmpc_jax.realtime.valve_duties
# ----------------------------------------------------------------------------------------


def _valves_lib(folder, single):
    lib = folder / ("libvalves_f.so" if single else "libvalves.so")
    subprocess.run(["gcc", *STRICT.split(), *(["-DNGMPC_SINGLE"] if single else []), "-fPIC", "-shared",
                    "ngmpc_valves.c", "-o", str(lib), "-lm"], cwd=folder, check=True, capture_output=True)
    real = ctypes.c_float if single else ctypes.c_double
    f = ctypes.CDLL(str(lib)).ngmpc_valve_duties
    f.restype = ctypes.c_int
    f.argtypes = [real, real, ctypes.POINTER(ctypes.c_ubyte), ctypes.POINTER(ctypes.c_ubyte)]

    def call(u, u_max):
        a, b = ctypes.c_ubyte(7), ctypes.c_ubyte(7)
        rc = f(u, u_max, ctypes.byref(a), ctypes.byref(b))
        return rc, (a.value, b.value)
    return call


def _valve_inputs():
    rng = np.random.default_rng(5)
    halves = np.arange(0, 256) + 0.5
    us = np.concatenate([halves, -halves, np.arange(-260, 261, 1.0), rng.uniform(-300, 300, 3000),
                         [0.0, -0.0, 1e-300, -1e-300, 5e-324, 254.49999999999997, 255.0, 255.00000000000003, 256.0,
                          1e6, -1e6, 1.7e308, -1.7e308, math.nan, math.inf, -math.inf]])
    u_maxes = [255.0, 200.0, 100.0, 1.0, 1e-3, 1e300, 0.0, -1.0, math.nan, math.inf]
    return us, u_maxes


def _python_duties(u, u_max):
    try:
        return 0, valve_duties(u, u_max)
    except ValueError:
        return -1, (0, 0)


@pytest.mark.parametrize("single", [False, True], ids=["double", "float"])
def test_c_valve_duties_match_the_python_mapping(bundle, single):
    doc, d = bundle
    if doc["mpc"]["n_constrained"] != 1:
        pytest.skip("the mapping does not depend on the gains: one bundle is enough")
    call = _valves_lib(d, single)
    us, u_maxes = _valve_inputs()
    n_invalid = 0
    for u_max in u_maxes:
        for u in us:
            if single:   # the float build sees the inputs rounded to float
                with np.errstate(over="ignore"):
                    u, u_max_in = float(np.float32(u)), float(np.float32(u_max))
            else:
                u_max_in = u_max
            rc_c, got = call(u, u_max_in)
            rc_py, want = _python_duties(u, u_max_in)
            assert rc_c == rc_py, (u, u_max_in, rc_c, got)
            n_invalid += rc_c != 0
            if rc_c:
                assert got == (0, 0)
            elif not single:
                assert got == want, (u, u_max)
            else:   # float arithmetic may round a duty near a half count the other way
                assert (got[0] > 0) == (want[0] > 0) or max(got + want) <= 1, (u, u_max, got, want)
                assert abs(got[0] - want[0]) <= 1 and abs(got[1] - want[1]) <= 1, (u, u_max, got, want)
    assert n_invalid > 3 * len(us)   # NaN, infinities and bad u_max were exercised


# ----------------------------------------------------------------------------------------
# The QP's measured iteration bound
# ----------------------------------------------------------------------------------------


def _qp_lib(folder, single):
    lib = folder / ("libqp_f.so" if single else "libqp.so")
    subprocess.run(["gcc", "-std=c99", "-O2", "-DNGMPC_EXPOSE_QP", *(["-DNGMPC_SINGLE"] if single else []), "-fPIC",
                    "-shared", "ngmpc_controller.c", "-o", str(lib), "-lm"], cwd=folder, check=True,
                   capture_output=True)
    return ctypes.CDLL(str(lib)), ctypes.c_float if single else ctypes.c_double


def test_iteration_bound_is_recorded_and_covers_the_c(bundle):
    doc, d = bundle
    b = doc["mpc"]["qp"]["iteration_bound"]
    assert set(b) == qp_bound.KEYS and b["value"] <= doc["mpc"]["qp"]["max_iterations"] and b["stress_cut"] == 0
    if doc["mpc"]["n_constrained"] == 1:
        assert b["value"] == 0 and b["stress_samples"] == 0
        return
    assert b["value"] == max(b["test_vectors_max"], b["stress_max"]) >= 1 and b["stress_samples"] >= 1000
    mp, q = doc["mpc"], doc["mpc"]["qp"]
    scale, tv_xs, tv_up = qp_bound._test_vector_instances(doc)
    xs, u_prev = qp_bound.stress_set(doc, scale, b["stress_samples"])
    xs, u_prev = np.vstack([xs, tv_xs]), np.r_[u_prev, tv_up]
    Kz = np.asarray(q["Kz"])
    N, P = len(q["c"]), len(q["nu"])
    for single in (False, True):
        lib, real = _qp_lib(d, single)
        worst, differ = 0, []
        for i, (x, up) in enumerate(zip(xs, u_prev)):
            l, h = dual_qp.row_bounds(mp["n_constrained"], float(up), mp["u_min"], mp["u_max"], mp["du_min"],
                                      mp["du_max"])
            z, it = (real * N)(), ctypes.c_int()
            rc = lib.ngmpc_qp_solve((real * N)(*(-(Kz @ x))), (real * P)(*l), (real * P)(*h), z, ctypes.byref(it))
            assert rc == 1
            worst = max(worst, it.value)
            if not single and it.value != dual_qp.solve(q, -(Kz @ x), l, h, q["max_iterations"])[4]:
                differ.append(i)
        assert worst <= b["value"], (single, worst, b)
        # In double the C takes the NumPy reference's path on every instance, degenerate vertices
        # included (u(k-1) at a limit, every amplitude row through the origin). Before the
        # tolerance counted the round-off the steps leave in z, 97 of m5's 337 test-vector
        # instances differed, by up to 8 iterations, and the harness went past the bound.
        assert not differ, (len(differ), len(xs), differ[:10])


@pytest.mark.parametrize("edit, message", [
    (lambda b, q: b.update(value=b["value"] + 1), "iteration_bound.value"),
    (lambda b, q: b.update(stress_max=b["stress_max"] + 2, value=b["value"] + 2), "iteration_bound"),
    (lambda b, q: b.update(stress_samples=10), "stress_samples"),
    (lambda b, q: b.update(extra=1), "must be an object"),
    (lambda b, q: b.update(value=q["max_iterations"] + 1), "max_iterations"),
    (lambda b, q: b.update(value="5"), "an integer"),
])
def test_verify_recomputes_the_iteration_bound(bundle, edit, message):
    doc, _ = bundle
    if doc["mpc"]["n_constrained"] == 5:
        pytest.skip("one bundle with the QP (m9_rate) and one without (m1) are enough")
    if doc["mpc"]["n_constrained"] == 1 and "stress_samples" in message:
        pytest.skip("n_constrained = 1 has no stress set")
    forged = copy.deepcopy(doc)
    edit(forged["mpc"]["qp"]["iteration_bound"], forged["mpc"]["qp"])
    text = dumps(forged)
    with pytest.raises(GainFileError, match=message):
        check_document(json.loads(text), text)


def test_a_file_without_the_iteration_bound_is_still_read(bundle):
    doc, _ = bundle
    old = copy.deepcopy(doc)
    del old["mpc"]["qp"]["iteration_bound"]
    text = dumps(old)
    check_document(json.loads(text), text)


def test_a_file_counted_by_the_earlier_search_is_read_not_recomputed(bundle):
    """A gain file exported before the tolerance counted ``|z_u|`` (its ``method`` says so) carries
    the earlier search's counts (m5: 9, now 6): verify reads it as it reads a file without the
    bound; the same counts under the current method text are refused."""
    doc, _ = bundle
    if doc["mpc"]["n_constrained"] == 1:
        pytest.skip("n_constrained = 1: no search")
    for method, ok in ((next(iter(qp_bound.LEGACY_METHOD_TEXTS)), True), (qp_bound.METHOD_TEXT, False)):
        old = copy.deepcopy(doc)
        b = old["mpc"]["qp"]["iteration_bound"]
        b.update(method=method, value=b["value"] + 3, test_vectors_max=b["value"] + 3)
        text = dumps(old)
        if ok:
            check_document(json.loads(text), text)
        else:
            with pytest.raises(GainFileError, match="iteration_bound"):
                check_document(json.loads(text), text)


# ----------------------------------------------------------------------------------------
# The MATLAB/Octave controller under GNU Octave
# ----------------------------------------------------------------------------------------


def _octave():
    exe = shutil.which("octave-cli") or shutil.which("octave")
    if exe is None:
        pytest.skip("GNU Octave is not installed here (apt-get install -y octave; .ci/run installs it where it can)")
    return exe


def test_octave_controller_reproduces_the_test_vectors(bundle, tmp_path):
    doc, d = bundle
    exe = _octave()
    fresh = _fresh_copy(d, tmp_path)
    script = ("[w, u, st] = ngmpc_check('gains.json'); dlmwrite('octave_u.csv', [u st], 'precision', '%.17g');"
              "ngmpc_gains; g = ngmpc; s = ngmpc_init(g); bad = [NaN, Inf, -Inf, 1e9, -1e9];"
              "out = zeros(numel(bad), 2);"
              "for i = 1:numel(bad), [v, s] = ngmpc_step(s, g, bad(i), NaN); out(i, :) = [v, s.status]; end;"
              "dlmwrite('octave_bad.csv', out, 'precision', '%.17g');")
    p = subprocess.run([exe, "--quiet", "--no-init-file", "--eval", script], cwd=fresh, capture_output=True,
                       text=True, timeout=600)
    assert f"ngmpc_check: {len(doc['test_vectors']['u_pwm'])} test samples" in p.stdout, p.stdout + p.stderr
    got = np.loadtxt(fresh / "octave_u.csv", delimiter=",")
    tv = doc["test_vectors"]
    np.testing.assert_allclose(got[:, 0], tv["u_pwm"], rtol=0, atol=1e-9)
    assert got[:, 1].astype(int).tolist() == tv["status"]
    bad = np.loadtxt(fresh / "octave_bad.csv", delimiter=",")
    mp = doc["mpc"]
    assert np.all(np.isfinite(bad[:, 0])) and np.all((bad[:, 0] >= mp["u_min"]) & (bad[:, 0] <= mp["u_max"]))
    assert np.all(bad[:, 1].astype(int) & 1) and np.all(bad[:, 1].astype(int) & 2)
