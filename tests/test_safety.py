"""What the controller does with bad measurements and references (docs/gain-file.md, "Input checks"):
the JAX loop, the real-time controller (piqp and the C's path) and the generated C agree to 1e-9
on sequences full of NaN, infinities and out-of-range values, never emit a non-finite command or
one outside the limits, never poison their state, and recover when good samples return."""

import json

import numpy as np
import pytest

import ngmpc_jax as ng
from ngmpc_jax.config import load_config
from ngmpc_jax.controller import R_CLAMPED, R_INVALID, Y_INVALID
from ngmpc_jax.export import gain_document, record_test_vectors
from ngmpc_jax.gainfile import controller_from_document, dumps

from .conftest import PAPER
from .test_export import CController, _write_bundle

NAN, INF = float("nan"), float("inf")
CASES = {"m1": [], "m3_rate": ["mpc.n_constrained=3", "mpc.du_min=-40.0", "mpc.du_max=40.0"]}


def _schedule(T=1500):
    """Steps of the reference with hostile samples in both inputs."""
    r = np.full(T, 120.0)
    r[500:1000] = 40.0
    r[1000:] = 150.0
    fault = np.zeros(T, bool)
    y_bad = np.zeros(T)
    for k, v in [(30, NAN), (31, INF), (32, -INF), (60, 1e300), (61, -1e300), (90, 1e9), (91, -1e9), (200, NAN),
                 (520, NAN), (521, NAN), (522, NAN), (523, NAN), (524, NAN), (700, INF), (1010, 401.0),
                 (1011, -201.0), (1200, NAN)]:
        fault[k], y_bad[k] = True, v
    for k, v in [(100, NAN), (101, INF), (102, -INF), (300, 1e300), (301, -50.0), (600, 250.0), (1100, NAN)]:
        r[k] = v
    return r, y_bad, fault


@pytest.fixture(scope="module", params=list(CASES))
def bundle(request, tmp_path_factory):
    cfg = load_config(PAPER, CASES[request.param])
    text = dumps(gain_document(cfg, ng.params_from_config(cfg)))
    doc = json.loads(text)
    d = tmp_path_factory.mktemp(request.param)
    _write_bundle(d, doc, text)
    return cfg, doc, d


def test_jax_realtime_and_c_agree_on_hostile_inputs(bundle):
    cfg, doc, d = bundle
    r, y_bad, fault = _schedule()
    y_fed, u_jax, st_jax = record_test_vectors(cfg, ng.params_from_config(cfg), r, y_bad, fault)
    c = CController(d, len(doc["augmented"]["A"]))
    ctls = {"piqp": controller_from_document(doc, "piqp"), "dual": controller_from_document(doc, "dual"), "C": c}
    mp = doc["mpc"]
    for name, ctl in ctls.items():
        u, st = [], []
        for y, rr in zip(y_fed, r):
            u.append(ctl.step(y, rr))
            st.append(ctl.status)
            if name != "C":
                assert np.all(np.isfinite(ctl.xhat)) and np.isfinite(ctl.u_prev)
            else:
                assert np.all(np.isfinite(np.array(c.state.xhat[:])))
        u = np.array(u)
        assert np.all(np.isfinite(u)) and np.all(u <= mp["u_max"]) and np.all(u >= mp["u_min"]), name
        np.testing.assert_allclose(u, u_jax, rtol=0, atol=1e-9, err_msg=name)
        np.testing.assert_array_equal(np.array(st), st_jax, err_msg=name)
    # the faults were seen for what they are
    assert np.all((st_jax[fault] & Y_INVALID) != 0) and np.all((st_jax[~fault] & Y_INVALID) == 0)
    assert np.all((st_jax[[100, 101, 102, 1100]] & R_INVALID) != 0)
    assert np.all((st_jax[[300, 301, 600]] & R_CLAMPED) != 0)
    assert np.all(np.abs(u_jax[fault]) <= np.abs(np.concatenate([[0.0], u_jax[:-1]]))[fault])  # valves close


def test_recovery_after_faults(bundle):
    """With the faults the loop still settles where the fault-free loop does."""
    cfg, doc, _ = bundle
    params = ng.params_from_config(cfg)
    r, y_bad, fault = _schedule()
    r_clean = np.where(np.isfinite(r), r, np.nan)
    r_clean = np.clip(np.where(np.isnan(r_clean), np.roll(r_clean, 1), r_clean), 0.0, 200.0)
    y_f, u_f, _ = record_test_vectors(cfg, params, r, y_bad, fault)
    y_c, u_c, _ = record_test_vectors(cfg, params, r_clean, np.zeros(r.size), np.zeros(r.size, bool))
    for end in (499, 999, 1499):
        assert abs(y_f[end] - y_c[end]) < 0.05, (end, y_f[end], y_c[end])
    assert abs(y_f[-1] - 150.0) < 0.05


def test_one_bad_sample_is_a_transient_not_a_poisoning():
    cfg = load_config(PAPER)
    params = ng.params_from_config(cfg)
    T = 800
    r = np.full(T, 100.0)
    clean = record_test_vectors(cfg, params, r, np.zeros(T), np.zeros(T, bool))
    for bad in (NAN, INF, -INF, 1e300):
        fault = np.zeros(T, bool)
        fault[400] = True
        y, u, st = record_test_vectors(cfg, params, r, np.full(T, bad), fault)
        assert st[400] & Y_INVALID and not st[401] & Y_INVALID
        assert np.all(np.isfinite(u)) and np.max(np.abs(u)) <= 255.0
        assert abs(y[-1] - clean[0][-1]) < 0.01 and abs(u[-1] - clean[1][-1]) < 1.0


def test_the_command_never_passes_a_limit_by_rounding():
    """u = u_prev + du rounded up can pass u_max by an ulp; the controller clips u itself."""
    cfg = load_config(PAPER, ["mpc.u_max=254.99999999999997", "mpc.u_min=-254.99999999999997"])
    params = ng.params_from_config(cfg)
    T = 300
    r = np.full(T, 150.0)
    r[150:] = 0.0
    _, u, _ = record_test_vectors(cfg, params, r, np.zeros(T), np.zeros(T, bool))
    assert np.max(u) <= cfg.mpc.u_max and np.min(u) >= cfg.mpc.u_min
    res = ng.rollout(ng.LoopSpec.from_config(cfg, steps=400, trajectories=True, dtype="float32"), params,
                     np.array([150.0]), ng.plant_from_config(cfg.plant))
    us = np.asarray(res.us)
    assert np.max(np.abs(us)) <= np.float32(cfg.mpc.u_max)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_montecarlo_on_the_physics_plant_never_reports_rounding_as_a_violation(tmp_path, dtype, capsys):
    """float32: max |u| was 255.00001525878906 (one rounding step) and failed as constraint_violated;
    float64: the histogram of a constant max |u| crashed ("Too many bins for data range")."""
    from ngmpc_cli.main import main

    out = tmp_path / "mc"
    rc = main(["montecarlo", str(PAPER.parent / "physics.toml"), "--n", "24", "--seed", "3", "--out", str(out),
               "--no-progress", "--set", "experiment.duration_s=4", "--set", f'montecarlo.dtype="{dtype}"'])
    _, err = capsys.readouterr()
    assert rc == 0, err
    s = json.loads((out / "summary.json").read_text())
    assert s["failures"]["constraint_violated"] == 0
    assert s["metrics"]["max_abs_u_pwm"]["max"] <= 255.0
    assert (out / "histograms.png").stat().st_size > 0
