"""The jitted, batched closed loop against a plain NumPy loop, a Python loop over scenarios,
float64, finite differences and hand-computed metrics."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import ngmpc_jax as ng
from ngmpc_jax import metrics as M

from . import reference as ref

TS = 0.01


_LOOP_KEYS = ("band", "dtype", "trajectories", "smooth", "remat")


def _loop(static, steps, **kw):
    return ng.LoopSpec("ng-cmpc", static, steps, TS, **{k: v for k, v in kw.items() if k in _LOOP_KEYS})


def _extra(kw):
    return {k: v for k, v in kw.items() if k not in _LOOP_KEYS}


def _run(paper_design, params, dist, steps=2000, **kw):
    plant, _, static, _ = paper_design
    return ng.rollout(_loop(static, steps, **kw), params, jnp.asarray(dist, jnp.float64), plant, **_extra(kw))


@pytest.mark.parametrize("controller", ["ng-cmpc", "cmpc"])
def test_jax_loop_matches_plain_numpy_loop(paper_cfg, paper_design, controller):
    plant, _, _, d = paper_design
    params = ng.controllers.get(controller).params(paper_cfg)
    res = _run(paper_design, params, [50.0, 100.0, 150.0], trajectories=True)
    for i, r in enumerate([50.0, 100.0, 150.0]):
        ys, us = ref.closed_loop_numpy(np.asarray(plant.Ap), np.asarray(plant.Bp), np.asarray(plant.Cp),
                                       np.asarray(d.K_mpc), np.asarray(d.K_obs), r, 2000,
                                       float(params.k), float(params.e_max))
        np.testing.assert_allclose(np.asarray(res.ys[i]), ys, atol=1e-9)
        np.testing.assert_allclose(np.asarray(res.us[i]), us, atol=1e-9)
        assert np.max(np.abs(us)) <= 255.0


@pytest.mark.parametrize("controller", ["ng-cmpc", "cmpc"])
def test_moves_from_a_start_position_match_the_numpy_loop(paper_cfg, paper_design, controller):
    """Extending 80 -> 130 mm, retracting 150 -> 60 mm and holding at 90 mm, from rest there:
    trajectories against the plain NumPy loop started at rest at the same place, metrics of the
    move in its own direction against the metrics of the mirrored trajectory, and the hold
    bumpless (u = 0 exactly, the rod does not move)."""
    plant, _, static, d = paper_design
    params = ng.controllers.get(controller).params(paper_cfg)
    starts, refs = [80.0, 150.0, 90.0], [130.0, 60.0, 90.0]
    res = ng.rollout(_loop(static, 2000, trajectories=True), params, jnp.asarray(refs), plant, start_mm=jnp.asarray(starts))
    for i, (y0, r) in enumerate(zip(starts, refs)):
        ys, us = ref.closed_loop_numpy(np.asarray(plant.Ap), np.asarray(plant.Bp), np.asarray(plant.Cp),
                                       np.asarray(d.K_mpc), np.asarray(d.K_obs), r, 2000,
                                       float(params.k), float(params.e_max), y0=y0)
        np.testing.assert_allclose(np.asarray(res.ys[i]), ys, atol=1e-8)
        np.testing.assert_allclose(np.asarray(res.us[i]), us, atol=1e-8)
        if r != y0:
            s = np.sign(r - y0)
            want = ng.step_metrics_np(s * (ys - y0), us, s * (r - y0), TS)
            for name in M.METRIC_NAMES:
                np.testing.assert_allclose(float(getattr(res.metrics, name)[i]), want[name], rtol=1e-9, atol=1e-9,
                                           err_msg=f"{name} {y0} -> {r}")
    hold_u, hold_y = np.asarray(res.us[2]), np.asarray(res.ys[2])
    assert np.all(hold_u == 0.0) and np.abs(hold_y - 90.0).max() < 1e-9
    assert float(res.metrics.overshoot_pct[1]) < 20.0  # the retract move is scored as a move, not as -90 mm of error


def test_streaming_metrics_equal_metrics_of_stored_trajectories(paper_cfg, paper_design):
    params = ng.params_from_config(paper_cfg)
    dist = [20.0, 50.0, 100.0, 150.0, 200.0]
    res = _run(paper_design, params, dist, trajectories=True)
    for i, r in enumerate(dist):
        want = ng.step_metrics_np(res.ys[i], res.us[i], r, TS)
        for name in M.METRIC_NAMES:
            np.testing.assert_allclose(float(getattr(res.metrics, name)[i]), want[name], rtol=1e-9, atol=1e-12,
                                       err_msg=f"{name} at {r} mm")


def _stream(y, u, r, band=0.02):
    """Drive the streaming accumulator over a given sequence."""
    steps = len(y)
    ss = M.ss_window_samples(TS, steps)

    def body(c, yu):
        yk, uk = yu
        return M.metrics_update(c, yk, uk, uk, r, Ts=TS, band=band, steps=steps, ss_samples=ss), None

    c, _ = jax.lax.scan(body, M.metrics_init(jnp.float64), (jnp.asarray(y), jnp.asarray(u)))
    return M.metrics_finalize(c, r, Ts=TS, steps=steps, ss_samples=ss)[0]


def test_metrics_on_a_hand_computed_sequence():
    # r = 10: y crosses 1 between k=1 (0.5) and k=2 (2.5): t10 = (1 + 0.25) Ts;
    # crosses 9 between k=4 (8) and k=5 (12): t90 = (4 + 0.25) Ts; rise = 3 Ts.
    # Last sample outside 10 +- 0.2 is k=6 (10.5): settling = 7 Ts. Overshoot 20 %.
    y = [0.0, 0.5, 2.5, 5.0, 8.0, 12.0, 10.5, 10.1] + [10.0] * 200
    u = [100.0, -255.0] + [3.0] * (len(y) - 2)
    m = _stream(y, u, 10.0)
    assert float(m.rise_time_s) == pytest.approx(3 * TS, abs=1e-12)
    assert float(m.settling_time_s) == pytest.approx(7 * TS, abs=1e-12)
    assert float(m.overshoot_pct) == pytest.approx(20.0, abs=1e-10)
    assert float(m.steady_state_error_mm) == pytest.approx(0.0, abs=1e-12)
    assert float(m.max_abs_u_pwm) == 255.0
    # never reaches 90 %, never settles, ends 2 mm short: e_ss over the last 100 samples
    m = _stream([0.0] + [8.0] * 150, [0.0] * 151, 10.0)
    assert np.isnan(float(m.rise_time_s)) and np.isnan(float(m.settling_time_s))
    assert float(m.steady_state_error_mm) == pytest.approx(2.0)
    assert float(m.overshoot_pct) == 0.0
    # inside the band from the first sample: settling time 0
    m = _stream([10.0] * 150, [0.0] * 150, 10.0)
    assert float(m.settling_time_s) == 0.0


def test_vmap_equals_python_loop_over_scenarios(paper_cfg, paper_design):
    base = ng.params_from_config(paper_cfg)
    ks = [0.0, 6.0, 12.0, 20.0]
    Rs = [0.1, 0.5, 0.05, 1.0]
    alphas = [0.1, 0.3, 0.0, 0.5]
    dist = [30.0, 80.0, 120.0, 190.0]
    batched = ng.Params(k=jnp.asarray(ks), e_max=jnp.full(4, 0.1), R=jnp.asarray(Rs),
                        alpha=jnp.asarray(alphas), poles=jnp.tile(base.poles, (4, 1)))
    res = _run(paper_design, batched, dist, steps=600, trajectories=True)
    for i in range(4):
        p = base._replace(k=jnp.asarray(ks[i]), R=jnp.asarray(Rs[i]), alpha=jnp.asarray(alphas[i]))
        one = _run(paper_design, p, [dist[i]], steps=600, trajectories=True)
        np.testing.assert_allclose(np.asarray(res.ys[i]), np.asarray(one.ys[0]), atol=1e-10)
        for name in M.METRIC_NAMES:
            np.testing.assert_allclose(float(getattr(res.metrics, name)[i]), float(getattr(one.metrics, name)[0]),
                                       atol=1e-10)


def test_float32_agrees_with_float64(paper_cfg, paper_design):
    params = ng.params_from_config(paper_cfg)
    dist = [50.0, 100.0, 150.0, 200.0]
    r64 = _run(paper_design, params, dist, trajectories=True, dtype="float64")
    r32 = _run(paper_design, params, dist, trajectories=True, dtype="float32")
    assert r32.ys.dtype == jnp.float32
    err = np.max(np.abs(np.asarray(r32.ys, np.float64) - np.asarray(r64.ys)))
    assert err < 1e-3, f"float32 deviates by {err} mm"


def test_no_recompilation_on_second_call(paper_cfg, paper_design):
    params = ng.params_from_config(paper_cfg)
    _run(paper_design, params, [10.0, 20.0], steps=333)
    n = ng.rollout_jit._cache_size()
    _run(paper_design, params._replace(k=jnp.asarray(3.0), R=jnp.asarray(0.7)), [40.0, 90.0], steps=333)
    assert ng.rollout_jit._cache_size() == n


def test_grads_of_rollout_loss_in_k_emax_R(paper_cfg, paper_design):
    base = ng.params_from_config(paper_cfg)
    plant, _, static, _ = paper_design

    def loss(k, e_max, R):
        p = base._replace(k=k, e_max=e_max, R=R)
        res = ng.rollout(ng.LoopSpec("ng-cmpc", static, 150, TS), p, jnp.asarray([60.0, 110.0]), plant)
        s = res.smooth
        return jnp.mean(s.itae + 0.1 * s.soft_overshoot_pct + s.soft_settling_s + s.chatter)

    check_grads(loss, (12.0, 0.1, 0.1), order=1, modes=("fwd", "rev"), eps=1e-6, atol=1e-5, rtol=1e-5)
    g = jax.grad(loss, argnums=(0, 1, 2))(12.0, 0.1, 0.1)
    assert all(np.isfinite(float(x)) and float(x) != 0.0 for x in g)


def test_results_do_not_depend_on_the_device_count(tmp_path):
    """Regression: a batch of 3 on 2 devices (B equals the plant's dimension 3). Under
    closed_loop.MIN_SHARD scenarios a device it stays on one device; the sharded path is checked by
    test_the_sharded_qp_loop_equals_one_device_on_a_stick_slip_plant (slow)."""
    import json
    import os
    import subprocess
    import sys

    from .conftest import PAPER, ROOT

    outs = []
    for n in (1, 2):
        env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={n}")
        p = subprocess.run([sys.executable, "-m", "ngmpc_cli", "simulate", str(PAPER), "--json",
                            "--set", "experiment.duration_s=3", "--set", "mpc.n_constrained=3"],
                           capture_output=True, text=True, env=env, cwd=ROOT)
        assert p.returncode == 0, p.stderr
        outs.append(json.loads(p.stdout))
    assert outs[0] == outs[1]


@pytest.mark.slow  # 66 s, nearly all compiling (450 samples took as long); the only sharded QP-in-scan check: CI's slow pass
def test_the_sharded_qp_loop_equals_one_device_on_a_stick_slip_plant():
    """n_constrained 3 (the QP's while loops in the scan), float32, the physics plant (stick-slip)
    with perturbed rigs and a three-step profile, over 2 host devices: every stored command bit
    for bit as on one device, and the work really split over both. Handed to XLA as one
    partitioned program (``shard_map``, or ``jit`` of sharded arguments), the QP's float32
    arithmetic differed by an ulp at sample 40 of one rig and stick-slip made that 17,242 of
    135,000 commands different, by up to 25.6 counts."""
    from .conftest import ROOT, on_host_devices

    code = """
import jax, jax.numpy as jnp, numpy as np
import ngmpc_jax as ng
from ngmpc_jax import sharding
from ngmpc_jax.scenarios import draw_scenarios, perturbation_arrays, perturbation_static, simulated_plant
assert len(jax.devices()) == 2
meshes = []
real = sharding.per_device
def counted(fn, mesh, batched, shared):
    meshes.append(mesh.size)
    return real(fn, mesh, batched, shared)
sharding.per_device = counted
cfg = ng.load_config(%r, ["mpc.n_constrained=3"])
loop = ng.LoopSpec.from_config(cfg, "ng-cmpc", dtype="float32", smooth=False)
loop = loop.replace(profile=((0, 50.0), (300, 150.0), (600, 30.0)), steps=900, trajectories=True)
B = 150
scen = draw_scenarios(cfg, B, 7)
runs = [ng.rollout(loop, loop.controller.params(cfg), jnp.zeros(B), simulated_plant(cfg, scen, 1),
                   ng.plant_from_config(cfg.plant), perturbation=perturbation_arrays(scen, 0),
                   perturbation_static=perturbation_static(cfg, scen), devices=d)
        for d in (jax.devices()[:1], jax.devices())]
assert meshes == [2], meshes   # the second run was split over both devices
# B 150 does not split evenly into whole vectors: the padded result is cut on the first device
assert runs[1].us.sharding.device_set == {jax.devices()[0]} and runs[1].us.shape == runs[0].us.shape, runs[1].us.sharding
assert np.ptp(np.asarray(runs[0].us)) > 100
for a, b in zip(jax.tree.leaves(runs[0]), jax.tree.leaves(runs[1])):
    assert np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True), int(np.sum(np.asarray(a) != np.asarray(b)))
print("ok")
""" % str(ROOT / "configs" / "physics.toml")
    p = on_host_devices(code)
    assert p.returncode == 0 and p.stdout.strip() == "ok", p.stderr[-2000:]


def test_smooth_false_keeps_exact_metrics(paper_cfg, paper_design):
    params = ng.params_from_config(paper_cfg)
    a = _run(paper_design, params, [50.0, 150.0], steps=600)
    b = _run(paper_design, params, [50.0, 150.0], steps=600, smooth=False)
    for name in M.METRIC_NAMES:
        np.testing.assert_array_equal(np.asarray(getattr(a.metrics, name)), np.asarray(getattr(b.metrics, name)))
    assert all(float(jnp.max(jnp.abs(x))) == 0.0 for x in b.smooth)
    assert float(jnp.min(a.smooth.itae)) > 0.0


@pytest.mark.parametrize("controller", ["ng-cmpc", "cmpc", "pi", "pfc-o"])
def test_every_controller_starts_bumpless_anywhere_in_the_stroke(paper_cfg, controller):
    """At rest at 20, 90 and 190 mm with r = y0 (the identified model; the physics plant in
    tests/test_compare.py): the
    command stays 0 (within 1 count) and the rod does not move (0.01 mm)."""
    starts = jnp.asarray([20.0, 90.0, 190.0])
    loop = ng.LoopSpec.from_config(paper_cfg, controller, trajectories=True).replace(steps=300)
    ctrl = ng.controllers.get(controller)
    plant = ng.plant_from_config(paper_cfg.plant)
    res = ng.rollout(loop, ctrl.params(paper_cfg), starts, plant, start_mm=starts)
    assert np.abs(np.asarray(res.us)).max() <= 1.0
    assert np.abs(np.asarray(res.ys) - np.asarray(starts)[:, None]).max() < 0.01


def test_applied_command_is_the_state_of_a_step_that_produced_it(paper_design):
    """controller_applied against a plain NumPy transcription of the observer update: after a
    step whose command the drive clipped to 100 counts, the state is the one a step producing
    100 would have left; a non-finite applied command changes nothing."""
    from ngmpc_jax.controller import controller_applied, controller_init, controller_step

    plant, params, static, d = paper_design
    s0 = controller_init(d.A.shape[0], jnp.float64, 80.0, 0.0, static)
    s1, out = controller_step(d, params, static, s0, 80.0, 150.0)   # a 70 mm step: u = +255 (saturated)
    assert float(out.u) == 255.0
    s2 = controller_applied(d, static, s1, 100.0)
    A, B, K = (np.asarray(x, np.float64) for x in (d.A, d.B, d.K_obs))
    xh0 = np.r_[np.zeros(d.A.shape[0] - 1), 80.0]
    want = A @ xh0 + B.ravel() * (100.0 - 0.0) + K.ravel() * (80.0 - 80.0)
    np.testing.assert_allclose(np.asarray(s2.xhat), want, rtol=0, atol=1e-12)
    assert float(s2.u_prev) == 100.0
    for bad in (np.nan, np.inf, -np.inf):
        s3 = controller_applied(d, static, s1, bad)
        assert np.array_equal(np.asarray(s3.xhat), np.asarray(s1.xhat)) and float(s3.u_prev) == 255.0
    assert float(controller_applied(d, static, s1, 1e300).u_prev) == static.u_max
    s4 = controller_init(d.A.shape[0], jnp.float64, np.nan, np.inf, static)
    assert all(np.isfinite(float(x)) for x in s4.xhat) and float(s4.u_prev) == 0.0


def test_jax_and_realtime_engines_agree_on_moves_from_a_start(paper_cfg):
    """ngmpc simulate's two engines (the JAX rollout; the NumPy + piqp real-time controller with
    reset(y0) against the NumPy plant) on a retract and an extend move from 150 mm, n_constrained 3."""
    from ngmpc_jax.config import replace
    from ngmpc_jax.experiment import simulate

    cfg = replace(paper_cfg, {"experiment.start_mm": 150.0, "experiment.distances_mm": [-90.0, 30.0],
                              "mpc.n_constrained": 3, "experiment.duration_s": 5.0})
    a = simulate(cfg, engine="jax", trajectories=True)["results"]
    b = simulate(cfg, engine="realtime", trajectories=True)["results"]
    for x, y in zip(a, b):
        np.testing.assert_allclose(x["y_mm"], y["y_mm"], atol=1e-8)
        assert x["reference_mm"] == y["reference_mm"] and x["start_mm"] == 150.0
        for name in M.METRIC_NAMES:
            assert x[name] == pytest.approx(y[name], abs=1e-8), name


def test_a_reference_profile_matches_the_numpy_loop_and_scores_each_step(paper_cfg, paper_design):
    """experiment.profile [[0, 50], [5, 150], [10, 30], [15, 80]] from rest at 0: the trajectory
    against the plain NumPy loop driven by the same piecewise-constant r, and each step's metrics
    against step_metrics_np of its own slice, measured from the reference before it."""
    from ngmpc_jax.config import replace

    plant, _, static, d = paper_design
    prof = [[0.0, 50.0], [5.0, 150.0], [10.0, 30.0], [15.0, 80.0]]
    cfg = replace(paper_cfg, {"experiment.profile": prof})
    loop = ng.LoopSpec.from_config(cfg, "ng-cmpc", trajectories=True)
    assert loop.profile == ((0, 50.0), (500, 150.0), (1000, 30.0), (1500, 80.0))
    params = ng.params_from_config(cfg)
    res = ng.rollout(loop, params, jnp.asarray([0.0]), plant)
    r_seq = np.repeat([50.0, 150.0, 30.0, 80.0], 500)
    ys, us = ref.closed_loop_numpy(np.asarray(plant.Ap), np.asarray(plant.Bp), np.asarray(plant.Cp),
                                   np.asarray(d.K_mpc), np.asarray(d.K_obs), r_seq, 2000,
                                   float(params.k), float(params.e_max))
    np.testing.assert_allclose(np.asarray(res.ys[0]), ys, atol=1e-8)
    prev = 0.0
    for j, r in enumerate([50.0, 150.0, 30.0, 80.0]):
        sl = slice(500 * j, 500 * (j + 1))
        s = np.sign(r - prev)
        want = ng.step_metrics_np(s * (ys[sl] - prev), us[sl], s * (r - prev), TS)
        for name in M.METRIC_NAMES:
            np.testing.assert_allclose(float(getattr(res.metrics, name)[j]), want[name], rtol=1e-9, atol=1e-9,
                                       err_msg=f"{name} of step {j}")
        prev = r


def test_a_scenario_gives_the_same_bits_alone_and_in_any_batch(paper_cfg, paper_design):
    """With the exact QP in the loop (n_constrained = 3) and saturating moves, a scenario rolled
    out alone gives bit for bit what it gives inside batches of 9 and 2005: the rollout pads the
    scenario axis to whole vector lanes, so no batch runs as scalar code (docs/qp.md)."""
    import dataclasses

    plant, params, static, _ = paper_design
    spec = _loop(dataclasses.replace(static, n_constrained=3), 300)
    dist = np.linspace(-150.0, 190.0, 2005)
    dist[np.abs(dist) < 5.0] = 5.0
    metrics = lambda idx: {n: np.asarray(getattr(ng.rollout(spec, params, jnp.asarray(dist[idx]), plant).metrics, n))
                           for n in M.METRIC_NAMES}  # noqa: E731
    full = metrics(np.arange(2005))
    assert full["max_abs_u_pwm"].max() == 255.0   # the long moves saturate the valves
    nine = metrics(np.arange(9))
    for i in (0, 4, 8, 1000, 2004):
        alone = metrics(np.array([i]))
        for n in M.METRIC_NAMES:
            assert np.array_equal(alone[n][0], full[n][i], equal_nan=True), (i, n, alone[n][0], full[n][i])
            if i < 9:
                assert np.array_equal(nine[n][i], full[n][i], equal_nan=True), (i, n)


def test_computed_once_changes_no_bit_of_any_value():
    """x / one with the opaque one (made from x's own bits) is x, bit for bit, for every class of
    float and for random bit patterns (NaN's sign and payload aside, which no caller reads), batched
    or not; its gradient is 1."""
    from ngmpc_jax._soa import computed_once

    for dt, it in ((np.float32, np.int32), (np.float64, np.int64)):
        info = np.finfo(dt)
        xs = np.array([0.0, -0.0, 1.0, -1.5, info.tiny, info.tiny / 4, -info.tiny / 8, info.max, -info.max,
                       np.inf, -np.inf, 255.0, 1e-30, 3.3e3], dt)
        rng = np.random.default_rng(0)
        xs = np.concatenate([xs, (rng.standard_normal(500) * 10.0 ** rng.integers(-30, 30, 500)).astype(dt),
                             rng.integers(np.iinfo(it).min, np.iinfo(it).max, 2000, dtype=it).view(dt)])
        xs = xs[~np.isnan(xs)]
        assert xs.dtype == dt
        f = jax.jit(jax.vmap(lambda x: computed_once(x, -x)))
        a, b = f(xs)
        assert np.asarray(a).tobytes() == xs.tobytes() and np.asarray(b).tobytes() == (-xs).tobytes(), dt
        g = jax.jit(jax.vmap(jax.vmap(lambda x: computed_once(x)[0]), in_axes=(0,)))   # two batch axes
        assert np.asarray(g(np.stack([xs, xs[::-1]]))).tobytes() == np.stack([xs, xs[::-1]]).tobytes()
        (n,) = computed_once(dt(np.nan))
        assert np.isnan(n)
        d = jax.grad(lambda x: 3.0 * computed_once(x * x)[0])(dt(2.0))
        assert d == 12.0


def test_per_device_against_numpy_and_its_errors():
    """sharding.per_device on 2 host devices: each device's rows land where a P('batch') array
    keeps them, mixed dtypes and ranks, a shared Python float, a reversed device order; the
    values against NumPy. Bad inputs: one ValueError line each, naming what is wrong."""
    from .conftest import on_host_devices

    code = """
import jax, jax.numpy as jnp, numpy as np
from ngmpc_jax import sharding
devs = jax.devices()
assert len(devs) == 2
f = jax.jit(lambda b, s: {"y": b["x"] * s["k"] + b["i"].astype(jnp.float32)[:, None], "n": jnp.sum(b["x"], axis=1)})
x = np.arange(24, dtype=np.float32).reshape(8, 3)
i = np.arange(8, dtype=np.int16)
for order in (devs, devs[::-1]):
    mesh = sharding.batch_mesh(order)
    out = sharding.per_device(f, mesh, {"x": x, "i": i}, {"k": 2.0})
    assert np.array_equal(np.asarray(out["y"]), x * 2.0 + i[:, None].astype(np.float32))
    assert np.array_equal(np.asarray(out["n"]), x.sum(axis=1))
    assert [s.device for s in sorted(out["y"].addressable_shards, key=lambda s: s.index[0].start)] == list(order)
mesh = sharding.batch_mesh(devs)
bad = [({"x": x[:7], "i": i[:7]}, f, "rows"), ({"x": x, "i": np.int16(3)}, f, "scalar"),
       ({"x": x, "i": i}, jax.jit(lambda b, s: {"t": jnp.sum(b["x"])}), "scalar leaf")]
for b, g, word in bad:
    try:
        sharding.per_device(g, mesh, b, {"k": 2.0})
    except ValueError as e:
        assert word in str(e) and "\\n" not in str(e), str(e)
    else:
        raise AssertionError(word)
# rollout: one device asked for is the one it runs on; a padded 2-device batch is cut on the first
import ngmpc_jax as ng
cfg = ng.load_config("configs/paper.toml")
loop = ng.LoopSpec.from_config(cfg, "ng-cmpc", steps=40, smooth=False)
args = (loop, ng.params_from_config(cfg), np.linspace(10.0, 150.0, 150), ng.plant_from_config(cfg.plant))
one = ng.rollout(*args, devices=jax.devices()[1:]).metrics.overshoot_pct
assert one.devices() == {jax.devices()[1]}, one.devices()
two = ng.rollout(*args, devices=jax.devices()[::-1]).metrics.overshoot_pct
assert two.devices() == {jax.devices()[1]} and np.array_equal(np.asarray(one), np.asarray(two)), two.devices()
print("ok")
"""
    p = on_host_devices(code)
    assert p.returncode == 0 and p.stdout.strip() == "ok", p.stderr[-2000:]


def test_computed_once_refuses_integers_and_booleans():
    from ngmpc_jax._soa import computed_once

    for bad in (np.int32(3), np.arange(3), np.array([True, False])):
        with pytest.raises(TypeError, match="floating-point"):
            computed_once(bad)
