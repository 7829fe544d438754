"""Issue 17: the anti-hunting options (error dead band: hold / freeze; friction compensation) in
every implementation.

References: a plain NumPy transcription of the rules of docs/gain-file.md ("Anti-hunting
options") around the paper's law (n_constrained = 1: the clip of -K_mpc xs is the exact QP),
run against the nominal linear plant; the hunting criterion of [montecarlo] (peak-to-peak of y
over the last second above hunting_limit_mm) on the physics plant. Under test: the JAX loop,
the real-time controller (piqp and dual), the generated C (double, through ctypes), the MATLAB
controller under GNU Octave, the gain file (schema /3, /2 still read), verify, the config and
the tuner's parameter map.
"""

import json
import math
import shutil
import subprocess

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ngmpc_jax as ng
from ngmpc_jax.config import ConfigError, config_to_dict, load_config, replace
from ngmpc_jax.controller import controller_init, controller_step
from ngmpc_jax.controllers import get
from ngmpc_jax.design import make_design, static_from_config
from ngmpc_jax.export import gain_document, write_bundle
from ngmpc_jax.gainfile import GainFileError, SCHEMA, SCHEMA_V2, check_document, controller_from_document, dumps
from ngmpc_jax.model import plant_from_config

from .conftest import PAPER, ROOT
from .test_export import CController

ON = {"hold": ['anti_hunting.deadband="hold"', "anti_hunting.deadband_mm=0.3"],
      "freeze_comp": ['anti_hunting.deadband="freeze"', "anti_hunting.deadband_mm=0.3",
                      "anti_hunting.friction_comp=true", "anti_hunting.u_comp_pwm=15.0"],
      "comp": ["anti_hunting.friction_comp=true", "anti_hunting.u_comp_pwm=25.0"]}
RATE = ["mpc.n_constrained=3", "mpc.du_min=-40.0", "mpc.du_max=40.0"]
HOSTILE = (math.nan, math.inf, -math.inf, 1e300, -1e300, 5e-324, 1e9, -1e9)


def _sign(x):
    return 1.0 if x > 0 else (-1.0 if x < 0 else 0.0)


def numpy_loop(cfg, r, steps, y_fault=None):
    """The loop of docs/gain-file.md with the anti-hunting rules, n_constrained = 1, in plain NumPy
    (only the gains A, B, K_mpc, K_obs come from the design), on the nominal plant from rest at 0."""
    d = make_design(plant_from_config(cfg.plant), ng.params_from_config(cfg), static_from_config(cfg))
    A, B, K, L = (np.asarray(x, np.float64).reshape(-1) if x.ndim < 2 or 1 in x.shape else np.asarray(x, np.float64)
                  for x in (d.A, d.B, d.K_mpc, d.K_obs))
    Ap, Bp, Cp = (np.asarray(x, np.float64) for x in plant_from_config(cfg.plant))
    ah, mp, ng_ = cfg.anti_hunting, cfg.mpc, cfg.nonlinear_gain
    y_lo, y_hi, _, _ = cfg.safety_ranges()
    xp, xh, u_prev, us = np.zeros(len(Ap)), np.zeros(len(A)), 0.0, []
    for t in range(steps):
        y = float(Cp.reshape(-1) @ xp)
        if y_fault is not None and t in y_fault:
            y = y_fault[t]
        y_ok = math.isfinite(y) and y_lo <= y <= y_hi
        e = xh[-1] - r
        band = ah.deadband != "off" and abs(e) < ah.deadband_mm
        xs = xh.copy()
        xs[-1] = math.cosh(ng_.k * min(max(e, -ng_.e_max), ng_.e_max)) * e
        if band and ah.deadband == "freeze":
            xs[-1] = 0.0
        lo, hi = mp.u_min - u_prev, mp.u_max - u_prev
        du = -float(K @ xs) if y_ok else -u_prev
        if y_ok and band and ah.deadband == "hold":
            du = 0.0
        du = min(max(du, lo), hi)
        u = min(max(u_prev + du, mp.u_min), mp.u_max)
        du = u - u_prev
        xh = A @ xh + B * du + L * ((y - xh[-1]) if y_ok else 0.0)
        out = u
        if ah.friction_comp and y_ok and not band:
            out = min(max(u + ah.u_comp_pwm * _sign(-e), mp.u_min), mp.u_max)
        us.append(out)
        u_prev = u
        xp = Ap @ xp + Bp.reshape(-1) * out
    return np.asarray(us)


def jax_loop(cfg, r, steps, y_fault=None):
    plant = plant_from_config(cfg.plant)
    params, static = ng.params_from_config(cfg), static_from_config(cfg)
    d = make_design(plant, params, static)
    Ap, Bp, Cp = plant
    cs = controller_init(Ap.shape[0] + 1, jnp.float64, 0.0, 0.0, static)
    step = jax.jit(lambda cs, y: controller_step(d, params, static, cs, y, jnp.asarray(r, jnp.float64)))
    xp, us = jnp.zeros(Ap.shape[0]), []
    for t in range(steps):
        y = (Cp @ xp)[0]
        if y_fault is not None and t in y_fault:
            y = jnp.asarray(y_fault[t], jnp.float64)
        cs, out = step(cs, y)
        us.append(float(out.u))
        xp = Ap @ xp + Bp[:, 0] * out.u
    return np.asarray(us)


@pytest.mark.parametrize("case", list(ON))
def test_jax_loop_follows_the_numpy_transcription_of_the_rules(case):
    cfg = load_config(PAPER, ON[case])
    faults = {150: math.nan, 151: 1e9}
    for r in (20.0, 0.2):   # a move, and a target inside the band of the rest position's error
        want = numpy_loop(cfg, r, 400, faults)
        got = jax_loop(cfg, r, 400, faults)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    # the rules acted: the commands differ from the paper's loop
    plain = numpy_loop(load_config(PAPER), 20.0, 400, faults)
    assert np.max(np.abs(numpy_loop(cfg, 20.0, 400, faults) - plain)) > 1.0


def test_defaults_are_the_paper_and_zero_widths_change_no_bit():
    cfg = load_config(PAPER)
    assert not static_from_config(cfg).anti_hunting and cfg.anti_hunting.deadband == "off"
    assert controller_init(4, jnp.float64, 0.0, 0.0, static_from_config(cfg)).c_last is None
    assert "anti_hunting" not in config_to_dict(cfg)   # the paper's config writes no such section
    base = jax_loop(cfg, 20.0, 300)
    np.testing.assert_allclose(base, numpy_loop(cfg, 20.0, 300), rtol=0, atol=1e-9)
    for mode in ("hold", "freeze"):
        zero = load_config(PAPER, [f'anti_hunting.deadband="{mode}"', "anti_hunting.deadband_mm=0.0",
                                   "anti_hunting.friction_comp=true", "anti_hunting.u_comp_pwm=0.0"])
        assert np.array_equal(jax_loop(zero, 20.0, 300), base)   # |e| < 0 never holds; + 0 is exact


def test_physics_config_at_zero_width_is_the_paper_controller_bit_for_bit():
    """configs/physics.toml switches the options on at zero width: its Monte Carlo (float32 controller, exact
    stick/slip, quantisers, delay) gives the same bits as with the options off."""
    from tuning.montecarlo import run_montecarlo

    short = ["experiment.duration_s=3.0", "tuning.duration_s=3.0", 'physics_plant.friction="exact"',
             "montecarlo.envelope_scenarios=0"]
    on = load_config(PHYSICS, short)
    off = load_config(PHYSICS, short + ['anti_hunting.deadband="off"', "anti_hunting.friction_comp=false"])
    assert on.anti_hunting.deadband == "freeze" and on.anti_hunting.friction_comp and on.montecarlo.dtype == "float32"
    a = run_montecarlo(on, ng.params_from_config(on), 6, 3, progress=False)
    b = run_montecarlo(off, ng.params_from_config(off), 6, 3, progress=False)
    for key in a.metrics:
        assert np.array_equal(np.asarray(a.metrics[key]), np.asarray(b.metrics[key]), equal_nan=True), key


def test_gains_with_the_options_off_run_on_a_config_that_has_them_on(tmp_path):
    """Table 1's gains (options off) against physics.toml (on at zero width) run as they are; gains with an option
    on against a config with it off are refused, every mismatch named in one line."""
    from ngmpc_jax.experiment import controller_params

    phys = load_config(PHYSICS)
    p = controller_params(phys, "ng-cmpc", str(PAPER))
    assert float(p.deadband_mm) == 0.0 and float(p.u_comp_pwm) == 0.0 and float(p.k) == 12.0
    tuned = tmp_path / "tuned.toml"
    tuned.write_text(PHYSICS.read_text().replace("deadband_mm = 0.0", "deadband_mm = 0.05"))
    with pytest.raises(ConfigError, match=r"tuned.toml: anti_hunting.deadband is 'freeze' there but 'off' in .*"
                                          r"anti_hunting.friction_comp is true there but false in .*\(run with "
                                          r'--set anti_hunting.deadband="freeze" --set anti_hunting.friction_comp=true\)'):
        controller_params(load_config(PAPER), "ng-cmpc", str(tuned))


def _edited(src, dst, edits: dict):
    """``dst``: the config ``src`` with each key of ``edits`` (found exactly once) replaced by its value."""
    text = src.read_text()
    for old, new in edits.items():
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    dst.write_text(text)
    return dst


def test_gains_with_other_horizons_are_refused_naming_the_set_that_runs_them(tmp_path):
    """A tuned file with another prediction (or control) horizon is refused, saying which, with what the
    config has and the --set that runs the gains; with that --set they run, with their own R."""
    from ngmpc_jax.experiment import controller_params

    tuned = _edited(PAPER, tmp_path / "tuned.toml", {"Np = 20 ": "Np = 100 ", "R = 0.1 ": "R = 2.5 "})
    with pytest.raises(ConfigError, match=r"tuned.toml: mpc.Np is 100 there but 20 in .*paper.toml "
                                          r"\(run with --set mpc.Np=100\)$"):
        controller_params(load_config(PAPER), "ng-cmpc", str(tuned))
    p = controller_params(load_config(PAPER, ["mpc.Np=100"]), "ng-cmpc", str(tuned))
    assert float(p.R) == 2.5
    both = tmp_path / "both.toml"   # a horizon and an option at once: one message, every --set that runs them
    both.write_text(PHYSICS.read_text().replace("Np = 20 ", "Np = 100 "))
    with pytest.raises(ConfigError, match=r"both.toml: mpc.Np is 100 there but 20 in .*, anti_hunting.deadband is "
                                          r"'freeze' there but 'off' in .*\(run with --set mpc.Np=100 --set "
                                          r'anti_hunting.deadband="freeze" --set anti_hunting.friction_comp=true\)$'):
        controller_params(load_config(PAPER), "ng-cmpc", str(both))


def test_gains_with_another_constraint_horizon_are_refused(tmp_path):
    """n_constrained shapes the controller as the horizons do. Slow Laguerre functions (alpha 0.763, R 0.173:
    the tuned gains of configs/physics.toml) with n_constrained = 3 start a 150 mm step by driving the wrong way:
    the QP puts the third sample on its limit and the effort past the constrained samples, where the
    unconstrained optimum grows to 2700 counts. The first command against brute-force enumeration of the
    QP's active sets (from the Laguerre functions directly), in the JAX loop and the real-time controller."""
    import itertools

    import numpy as np

    from ngmpc_jax import controllers
    from ngmpc_jax.experiment import controller_params, simulate
    from ngmpc_jax.model import plant_from_config
    from ngmpc_jax.nonlinear_gain import scaled_error
    from ngmpc_jax.realtime import RealtimeController

    tuned = _edited(PHYSICS, tmp_path / "tuned.toml", {"alpha = 0.1 ": "alpha = 0.763 ", "R = 0.1 ": "R = 0.173 "})
    with pytest.raises(ConfigError, match=r"tuned.toml: mpc.n_constrained is 1 there but 3 in .*physics.toml "
                                          r"\(run with --set mpc.n_constrained=1\)$"):
        controller_params(load_config(PHYSICS, ["mpc.n_constrained=3"]), "ng-cmpc", str(tuned))

    cfg = load_config(tuned, ["mpc.n_constrained=3", "experiment.duration_s=0.2"])
    ctrl = controllers.get("ng-cmpc")
    params, static = ctrl.params(cfg), ctrl.static(cfg)
    d = ctrl.design(params, static, plant_from_config(cfg.plant), cfg.plant.Ts)
    Al, L0 = np.asarray(d.Al), np.asarray(d.L0).reshape(-1)
    Ls = [np.linalg.matrix_power(Al, i) @ L0 for i in range(8)]
    rows = np.array([np.sum(Ls[:i + 1], axis=0) for i in range(8)])    # u(k + i) - u(k - 1) per unit eta
    H, Psi = np.asarray(d.Omega), np.asarray(d.Psi)
    xs = np.zeros(Psi.shape[1])
    xs[-1] = scaled_error(-150.0, float(params.k), float(params.e_max), np)    # observer at rest, r = 150 mm
    f = Psi @ xs
    G, h = np.vstack([rows[:3], -rows[:3]]), np.full(6, 255.0)
    best = None
    for n in range(4):
        for S in map(list, itertools.combinations(range(6), n)):
            if any(a + 3 in S for a in S):
                continue   # a sample at both of its limits: no solution
            K = np.block([[2 * H, G[S].T], [G[S], np.zeros((n, n))]])
            eta = np.linalg.solve(K, np.r_[-2 * f, h[S]])[:3]
            if np.all(G @ eta <= h + 1e-9) and (best is None or eta @ H @ eta + 2 * f @ eta < best[0]):
                best = (eta @ H @ eta + 2 * f @ eta, eta)
    u_bf = rows @ best[1]
    assert u_bf[0] < -100.0 and u_bf[2] == pytest.approx(255.0) and u_bf[7] > 1000.0   # the wrong way first
    assert rows[7] @ np.linalg.solve(H, -f) > 2000.0                                  # unconstrained: far past
    out = simulate(cfg, distances_mm=[150.0], trajectories=True)["results"][0]
    assert out["u_pwm"][0] == pytest.approx(u_bf[0], abs=1e-6)
    rt = RealtimeController.from_design(d, params, static)
    assert rt.step(0.0, 150.0) == pytest.approx(u_bf[0], abs=1e-6)
    full = load_config(tuned)          # its own n_constrained = 1: full drive (the real-time controller)
    d1 = ctrl.design(ctrl.params(full), ctrl.static(full), plant_from_config(full.plant), full.plant.Ts)
    assert RealtimeController.from_design(d1, ctrl.params(full), ctrl.static(full)).step(0.0, 150.0) == pytest.approx(
        255.0, abs=1e-9)


@pytest.fixture(scope="module", params=[("freeze_comp", []), ("hold", RATE), ("comp", [])],
                ids=["freeze_comp", "hold_rate_qp", "comp"])
def bundle(request, tmp_path_factory):
    case, extra = request.param
    cfg = load_config(PAPER, ON[case] + extra)
    text = dumps(gain_document(cfg, ng.params_from_config(cfg), version=ng.__version__))
    doc = json.loads(text)
    d = tmp_path_factory.mktemp(case)
    write_bundle(d, doc, text)
    return cfg, doc, d


def _replay(ctl, tv):
    starts = dict(zip(tv["init_sample"], zip(tv["y0_mm"], tv["u0_pwm"])))
    u = []
    for k, (y, r) in enumerate(zip(tv["y_mm"], tv["r_mm"])):
        if k in starts:
            ctl.reset(*starts[k])
        u.append(ctl.step(y, r))
    return np.asarray(u)


def test_gain_file_records_the_options_and_verify_passes(bundle):
    cfg, doc, _ = bundle
    assert doc["schema"] == SCHEMA
    ah = doc["anti_hunting"]
    assert (ah["deadband"], ah["deadband_mm"], ah["friction_comp"], ah["u_comp_pwm"]) == (
        cfg.anti_hunting.deadband, cfg.anti_hunting.deadband_mm, cfg.anti_hunting.friction_comp,
        cfg.anti_hunting.u_comp_pwm)
    check_document(doc)


def test_realtime_and_c_reproduce_the_jax_recording_with_the_options_on(bundle):
    cfg, doc, d = bundle
    tv = doc["test_vectors"]
    u_jax = np.asarray(tv["u_pwm"])   # recorded by the JAX loop (export.record_test_vectors)
    for solver in ("piqp", "dual"):
        np.testing.assert_allclose(_replay(controller_from_document(doc, solver), tv), u_jax, rtol=0, atol=1e-9)
    c = CController(d, len(doc["augmented"]["A"]))
    np.testing.assert_allclose(_replay(c, tv), u_jax, rtol=0, atol=1e-9)
    # the recording exercises the rules: samples in the band, and compensated ones
    ctl = controller_from_document(doc, "dual")
    starts = dict(zip(tv["init_sample"], zip(tv["y0_mm"], tv["u0_pwm"])))
    in_band = comp = 0
    for k, (y, r) in enumerate(zip(tv["y_mm"], tv["r_mm"])):
        if k in starts:
            ctl.reset(*starts[k])
        r_c = min(max(r, doc["safety"]["r_min_mm"]), doc["safety"]["r_max_mm"]) if math.isfinite(r) else ctl.r_last
        in_band += abs(ctl.xhat[-1] - r_c) < ctl.deadband_mm
        ctl.step(y, r)
        comp += ctl.c_last != 0
    if cfg.anti_hunting.deadband != "off":
        assert in_band >= 100
    if cfg.anti_hunting.friction_comp:
        assert comp >= 50


def test_make_test_in_the_bundle_passes(bundle, tmp_path):
    _, doc, d = bundle
    fresh = tmp_path / "b"
    shutil.copytree(d, fresh)
    for f in fresh.glob("*.so"):
        f.unlink()
    p = subprocess.run(["make", "test"], cwd=fresh, capture_output=True, text=True)
    assert p.returncode == 0, p.stdout + p.stderr
    h = (fresh / "ngmpc_gains.h").read_text()
    want = {"off": 0, "hold": 1, "freeze": 2}[doc["anti_hunting"]["deadband"]]
    assert f"#define NGMPC_DEADBAND {want} " in h
    assert f"#define NGMPC_FRICTION_COMP {int(doc['anti_hunting']['friction_comp'])} " in h


def test_applied_with_compensation_is_the_rule(bundle):
    """After a step whose command u_out was applied as it is, applied(u_out) changes nothing; with
    another command u_a, the law's u(k-1) becomes clip(u_a - c_last) and xhat moves by B (that - u)."""
    cfg, doc, d = bundle
    if not cfg.anti_hunting.friction_comp:
        pytest.skip("no compensation")
    B = np.asarray(doc["augmented"]["B"])
    for ctl in (controller_from_document(doc, "dual"), CController(d, len(B))):
        ctl.reset(50.0, 0.0)
        for _ in range(5):
            u_out = ctl.step(50.8, 50.0)
        x0, up0, c0 = ctl.xhat.copy(), ctl.u_prev, u_out - ctl.u_prev
        assert c0 != 0
        ctl.applied(u_out)
        assert np.allclose(ctl.xhat, x0, rtol=0, atol=1e-12) and abs(ctl.u_prev - up0) <= 1e-12
        ctl.applied(u_out + 7.0)
        want = min(max(u_out + 7.0 - c0, doc["mpc"]["u_min"]), doc["mpc"]["u_max"])
        assert abs(ctl.u_prev - want) <= 1e-12
        np.testing.assert_allclose(ctl.xhat, x0 + B * (want - up0), rtol=0, atol=1e-9)


def test_hostile_inputs_give_finite_commands_within_the_limits(bundle):
    cfg, doc, d = bundle
    mp = doc["mpc"]
    rng = np.random.default_rng(17)
    seq = [(rng.choice(HOSTILE) if rng.uniform() < 0.3 else rng.uniform(-50, 250),
            rng.choice(HOSTILE) if rng.uniform() < 0.3 else rng.uniform(0, 200)) for _ in range(400)]
    params, static = ng.params_from_config(cfg), static_from_config(cfg)
    des = make_design(plant_from_config(cfg.plant), params, static)
    step = jax.jit(lambda cs, y, r: controller_step(des, params, static, cs, y, r))
    cs = controller_init(len(doc["augmented"]["A"]), jnp.float64, 0.0, 0.0, static)
    ctls = [controller_from_document(doc, "piqp"), controller_from_document(doc, "dual"),
            CController(d, len(doc["augmented"]["A"]))]
    for y, r in seq:
        cs, out = step(cs, jnp.asarray(y), jnp.asarray(r))
        us = [float(out.u)] + [c.step(y, r) for c in ctls]
        for c in ctls:
            c.applied(rng.choice(HOSTILE))
        assert all(math.isfinite(u) and mp["u_min"] <= u <= mp["u_max"] for u in us), (y, r, us)


def test_a_schema_2_file_is_read_with_the_options_off(tmp_path):
    cfg = load_config(PAPER)
    doc = json.loads(dumps(gain_document(cfg, ng.params_from_config(cfg), version=ng.__version__)))
    assert doc["anti_hunting"] == {**doc["anti_hunting"], "deadband": "off", "deadband_mm": 0.0,
                                   "friction_comp": False, "u_comp_pwm": 0.0}
    old = {k: v for k, v in doc.items() if k not in ("anti_hunting", "sha256")}
    old["schema"] = SCHEMA_V2
    old = json.loads(dumps(old))
    check_document(old)
    assert controller_from_document(old).deadband == "off"
    with pytest.raises(GainFileError, match="unknown key anti_hunting"):
        check_document(json.loads(dumps({**old, "anti_hunting": doc["anti_hunting"]})))
    with pytest.raises(GainFileError, match="missing key anti_hunting"):
        check_document(json.loads(dumps({**old, "schema": SCHEMA})))


@pytest.mark.parametrize("edit, message", [
    ({"deadband": "freeze", "deadband_mm": 0.5}, "anti_hunting.deadband is not the value of the embedded config"),
    ({"deadband_mm": 0.5}, "anti_hunting.deadband_mm must be in"),
    ({"deadband": "sometimes"}, "anti_hunting.deadband must be"),
    ({"friction_comp": 1}, "anti_hunting.friction_comp must be true or false"),
    ({"u_comp_pwm": -1.0}, "anti_hunting.u_comp_pwm must be in"),
])
def test_verify_refuses_an_edited_anti_hunting_section(edit, message):
    cfg = load_config(PAPER)
    doc = json.loads(dumps(gain_document(cfg, ng.params_from_config(cfg), version=ng.__version__)))
    doc["anti_hunting"].update(edit)
    with pytest.raises(GainFileError, match=message):
        check_document(json.loads(dumps(doc)))


@pytest.mark.parametrize("overrides, message", [
    (["anti_hunting.deadband_mm=1.0"], "anti_hunting.deadband_mm is 1 but anti_hunting.deadband = 'off'"),
    (['anti_hunting.deadband="sometimes"'], "anti_hunting.deadband must be 'off' or 'hold' or 'freeze'"),
    (['anti_hunting.deadband="hold"', "anti_hunting.deadband_mm=-1"], "anti_hunting.deadband_mm must be"),
    (["anti_hunting.u_comp_pwm=10"], "anti_hunting.u_comp_pwm is 10 but anti_hunting.friction_comp = false"),
    (["anti_hunting.friction_comp=1"], "anti_hunting.friction_comp must be true or false"),
    (['tuning.tuned=["bogus"]'], "tuning.tuned"),
])
def test_bad_anti_hunting_config_names_the_field(overrides, message):
    with pytest.raises(ConfigError, match=message):
        load_config(PAPER, overrides)


def test_only_the_gradient_tuners_run_the_smooth_forms():
    """The population search and the grid take no gradient: they score the exact rules of the exported controller;
    the gradient and hybrid tuners the smooth forms (so that gradients reach the widths)."""
    from tuning.problem import make_problem

    on = ['anti_hunting.deadband="freeze"', "anti_hunting.deadband_mm=0.1", "tuning.n_plants=1",
          'tuning.tuned=["R", "deadband_mm"]']
    for method, smooth in (("population", False), ("gradient", True), ("hybrid", True)):
        prob = make_problem(load_config(PAPER, on + [f'tuning.method="{method}"']))
        assert prob.loop.static.smooth_anti_hunting is smooth, method
    assert make_problem(load_config(PAPER, on + ['tuning.method="gradient"']),
                        smooth=False).loop.static.smooth_anti_hunting is False   # what the grid asks for


def test_tuning_an_option_that_is_off_is_refused_by_the_tuner():
    """Tuning an option that is switched off is refused by the tuner (not at load: a config that tunes the options
    still runs with one switched off)."""
    from tuning.problem import make_problem

    cfg = load_config(PAPER, ['tuning.tuned=["R", "deadband_mm"]', "tuning.n_plants=1"])
    with pytest.raises(ConfigError, match="tuning.tuned includes 'deadband_mm', which does nothing unless"):
        make_problem(cfg)
    load_config(PHYSICS, ['anti_hunting.deadband="off"'])   # physics.toml tunes deadband_mm: loads all the same


def test_cli_bad_anti_hunting_value_is_one_line_exit_2(tmp_path):
    import sys

    p = subprocess.run([sys.executable, "-m", "ngmpc_cli.main", "simulate", str(PAPER), "--out", str(tmp_path / "o"),
                        "--set", 'anti_hunting.deadband="sometimes"'], capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 2
    lines = [ln for ln in p.stderr.strip().splitlines() if "warning" not in ln]
    assert len(lines) == 1 and "anti_hunting.deadband" in lines[0], p.stderr


def test_tuner_maps_the_options_and_gradients_reach_them():
    from tuning.params import TuningSpace, to_params, to_theta

    cfg = load_config(PAPER, ['anti_hunting.deadband="freeze"', "anti_hunting.deadband_mm=0.5",
                              "anti_hunting.friction_comp=true", "anti_hunting.u_comp_pwm=10.0",
                              'tuning.tuned=["R", "deadband_mm", "u_comp_pwm"]'])
    space = TuningSpace.from_config(cfg.tuning)
    base = ng.params_from_config(cfg)
    th = to_theta(base, space)
    back = to_params(th, base, space)
    assert abs(float(back.deadband_mm) - 0.5) < 1e-12 and abs(float(back.u_comp_pwm) - 10.0) < 1e-9
    lo, hi = cfg.tuning.deadband_mm
    assert lo <= float(to_params({**th, "deadband_mm": jnp.asarray(40.0)}, base, space).deadband_mm) <= hi
    assert get("ng-cmpc").tunable(cfg)["deadband_mm"] == ("linear", (0.0, 3.0))

    # The tuner's smooth forms: the loss of a short move is differentiable in both options.
    import dataclasses

    from ngmpc_jax.closed_loop import rollout
    from ngmpc_jax.loop import LoopSpec

    loop = LoopSpec.from_config(cfg, "ng-cmpc", steps=300)
    loop = loop.replace(static=dataclasses.replace(loop.static, smooth_anti_hunting=True))
    plant = plant_from_config(cfg.plant)

    def loss(db, uc):
        res = rollout(loop, base._replace(deadband_mm=db, u_comp_pwm=uc), [20.0], plant)
        return jnp.sum(res.smooth.itae)

    g = jax.grad(loss, argnums=(0, 1))(jnp.asarray(0.5), jnp.asarray(10.0))
    assert all(np.isfinite(float(x)) and float(x) != 0.0 for x in g), g


def _octave():
    exe = shutil.which("octave-cli") or shutil.which("octave")
    if exe is None:
        pytest.skip("GNU Octave is not installed here")
    return exe


def test_octave_controller_reproduces_the_test_vectors_with_the_options_on(bundle, tmp_path):
    _, doc, d = bundle
    exe = _octave()
    fresh = tmp_path / "m"
    shutil.copytree(d, fresh)
    script = "[w, u, st] = ngmpc_check('gains.json'); dlmwrite('octave_u.csv', [u st], 'precision', '%.17g');"
    p = subprocess.run([exe, "--quiet", "--no-init-file", "--eval", script], cwd=fresh, capture_output=True,
                       text=True, timeout=600)
    assert "ngmpc_check:" in p.stdout, p.stdout + p.stderr
    got = np.loadtxt(fresh / "octave_u.csv", delimiter=",")
    np.testing.assert_allclose(got[:, 0], doc["test_vectors"]["u_pwm"], rtol=0, atol=1e-9)
    assert got[:, 1].astype(int).tolist() == doc["test_vectors"]["status"]


PHYSICS = ROOT / "configs" / "physics.toml"


def test_a_dead_band_ends_hunting_on_the_physics_plant():
    """Table 1's gains on a physics plant with exact stick/slip and 7 N of seal friction (the
    calibrated configs/physics.toml, 2.55 N of LuGre friction, does not hunt; at 7 N exact
    friction NG-CMPC does: docs/physics-plant.md) hunt (peak-to-peak over the last second above
    montecarlo.hunting_limit_mm) at every distance; the freeze of a 3 mm band ends it at every one."""
    from ngmpc_jax.experiment import simulate

    cfg = replace(load_config(PHYSICS), {"physics_plant.friction": "exact", "physics_plant.coulomb_N": 7.0,
                                         "physics_plant.static_N": 7.3})
    lim = cfg.montecarlo.hunting_limit_mm
    off = [r["peak_to_peak_mm"] for r in simulate(cfg)["results"]]
    on = [r["peak_to_peak_mm"] for r in simulate(replace(cfg, {"anti_hunting.deadband": "freeze",
                                                               "anti_hunting.deadband_mm": 3.0}))["results"]]
    assert min(off) > lim, off
    assert max(on) < lim, on


def test_exact_batch_friction_is_for_the_population_search_only():
    """Exact stick/slip in the tuning batch (tuning.batch_friction) runs the exact model; a gradient tuner on it
    is refused with the field named."""
    from tuning.batch import make_batch

    for method in ("gradient", "hybrid"):
        with pytest.raises(ConfigError, match="tuning.batch_friction = 'exact' needs tuning.method = 'population'"):
            load_config(PHYSICS, ['tuning.batch_friction="exact"', f'tuning.method="{method}"'])
    load_config(PAPER, ['tuning.batch_friction="exact"', 'tuning.method="gradient"'])   # linear plant: no friction
    with pytest.raises(ConfigError, match="tuning.batch_friction"):
        load_config(PHYSICS, ['tuning.batch_friction="smooth"'])
    for fr in ("lugre", "exact"):
        cfg = load_config(PHYSICS, [f'tuning.batch_friction="{fr}"', 'tuning.method="population"'])
        assert make_batch(cfg, 2, 1).plant.friction == fr
        assert make_batch(cfg, 2, 1, friction="lugre").plant.friction == "lugre"   # the baselines' gradient tuner


def test_an_anti_hunting_option_may_start_off():
    """A dead band or compensation starting at 0 (off) on its lower bound 0 is tuned from 0.1 % of the range;
    any other start on a bound is still refused."""
    from tuning.problem import make_problem

    on = ['anti_hunting.deadband="freeze"', "anti_hunting.friction_comp=true", "tuning.n_plants=1",
          'tuning.tuned=["R", "deadband_mm", "u_comp_pwm"]']
    prob = make_problem(load_config(PAPER, on))
    p0 = prob.params(prob.theta0())
    assert float(p0.deadband_mm) == pytest.approx(1e-3 * 3.0, rel=1e-9)   # bounds [0, 3] mm
    assert float(p0.u_comp_pwm) == pytest.approx(1e-3 * 80.0, rel=1e-9)   # bounds [0, 80] counts
    assert float(p0.R) == pytest.approx(0.1, rel=1e-12)
    with pytest.raises(ConfigError, match=r"tuning.deadband_mm bounds \[0.5, 3\] must strictly contain"):
        make_problem(load_config(PAPER, on + ["tuning.deadband_mm=[0.5, 3.0]"]))
    with pytest.raises(ConfigError, match=r"tuning.alpha bounds \[0.1, 0.9\] must strictly contain"):
        make_problem(load_config(PAPER, on[:2] + ['tuning.tuned=["alpha"]', "tuning.alpha=[0.1, 0.9]"]))
