"""Perturbation families against a plain NumPy plant, pole displacement, the Jury test, and
the Monte Carlo command (determinism across device counts, outputs, bad input)."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ngmpc_jax import perturbations as P
from ngmpc_jax.model import plant_init
from ngmpc_jax.stability import closed_loop_charpoly, controller_tf, jury_stable, tf_numerator

from . import reference as ref
from .conftest import PAPER, ROOT

FAMILY_CASES = {
    "gain": dict(gain=0.8),
    "asymmetric_gain": dict(gain_extend=1.1, gain_retract=0.7),
    "deadzone": dict(deadzone_extend=20.0, deadzone_retract=35.0),
    "delay": dict(delay=2),
    "friction": dict(stiction=25.0, coulomb=6.0),
    "pwm_quantise": dict(pwm_quantise=True),
    "end_stops": dict(end_stops=True),
    "all": dict(gain=0.9, gain_extend=1.05, gain_retract=0.8, deadzone_extend=10.0, deadzone_retract=12.0,
                delay=1, stiction=15.0, coulomb=5.0, pwm_quantise=True, end_stops=True),
}


def _jax_plant(plant, u_seq, kw, max_delay=3):
    nom = P.nominal_perturbation()
    pert = nom._replace(**{k: jnp.asarray(v, jnp.int32 if k == "delay" else jnp.float64)
                           for k, v in kw.items() if k not in ("pwm_quantise", "end_stops")})
    ps = P.PerturbationStatic(max_delay=max_delay, pwm_quantise=kw.get("pwm_quantise", False),
                              deadzone=True, gain=True, friction=True, end_stops=kw.get("end_stops", False),
                              stroke_mm=200.0)

    def body(s, u):
        y = s.plant.y
        return P.perturbed_step(plant, pert, ps, s, u), y

    _, ys = jax.lax.scan(body, P.perturbed_init(plant_init(3, jnp.float64), ps), jnp.asarray(u_seq))
    return np.asarray(ys)


@pytest.mark.parametrize("case", list(FAMILY_CASES))
def test_family_against_plain_numpy(paper_design, case):
    plant = paper_design[0]
    rng = np.random.default_rng(3)
    # piecewise-constant commands of both signs, some weak (stiction, dead-zone), some strong
    u_seq = np.repeat(rng.uniform(-255, 255, 40) * rng.choice([0.05, 1.0], 40), 25) + 0.3
    kw = FAMILY_CASES[case]
    want = ref.perturbed_plant_numpy(np.asarray(plant.Ap), np.asarray(plant.Bp), np.asarray(plant.Cp), u_seq, **kw)
    got = _jax_plant(plant, u_seq, kw)
    assert np.ptp(want) > 5.0  # the run moves the rod
    np.testing.assert_allclose(got, want, atol=1e-8 * (1 + np.abs(want).max()))
    if case == "end_stops":
        assert got.min() >= 0.0 and got.max() <= 200.0 and (got.max() == 200.0 or got.min() == 0.0)


def test_encoder_quantisation_and_noise():
    nom = P.nominal_perturbation()
    ps = P.PerturbationStatic(encoder=True, noise=True)
    key = jnp.asarray([7, 11], jnp.uint32)
    pert = nom._replace(encoder_mm=jnp.asarray(0.05), noise_std_mm=jnp.asarray(0.0), noise_key=key)
    ys = np.linspace(0, 10, 101)
    got = np.array([float(P.perturbed_measure(pert, ps, jnp.asarray(y), k)) for k, y in enumerate(ys)])
    np.testing.assert_allclose(got, np.round(ys / 0.05) * 0.05, atol=1e-12)
    # noise: y + sigma * z, z from the PCG hash and Box-Muller (NumPy transcription below)
    pert = pert._replace(encoder_mm=jnp.asarray(0.0), noise_std_mm=jnp.asarray(0.2))
    ks = jnp.arange(20000)
    meas = np.asarray(jax.vmap(lambda k: P.perturbed_measure(pert, ps, jnp.asarray(3.0), k))(ks))
    # (the library transforms in float32: agreement to float32 round-off)
    np.testing.assert_allclose(meas, 3.0 + 0.2 * _normals_numpy(7, 11, np.arange(20000)), atol=2e-6)
    import scipy.stats
    z = (meas - 3.0) / 0.2
    assert abs(z.mean()) < 0.03 and abs(z.std() - 1.0) < 0.02
    assert scipy.stats.kstest(z, "norm").pvalue > 0.01
    # different scenarios, different streams; uncorrelated
    other = _normals_numpy(7, 12, np.arange(20000))
    assert abs(np.corrcoef(z, other)[0, 1]) < 0.03


def _pcg_numpy(x):
    """Jarzynski and Olano's PCG hash, transcribed from the paper (JCGT 9(3), 2020)."""
    x = np.asarray(x, np.uint64) & 0xFFFFFFFF
    state = (x * 747796405 + 2891336453) & 0xFFFFFFFF
    word = (((state >> ((state >> 28) + 4)) ^ state) * 277803737) & 0xFFFFFFFF
    return ((word >> 22) ^ word) & 0xFFFFFFFF


def _normals_numpy(seed, index, ks):
    ks = np.asarray(ks, np.uint64)
    base = _pcg_numpy(np.uint64(seed) ^ _pcg_numpy(np.uint64(index)))
    h = _pcg_numpy(base ^ ks)
    u1 = ((h >> 16).astype(np.float64) + 0.5) / 2**16
    u2 = ((h & 0xFFFF).astype(np.float64) + 0.5) / 2**16
    return np.sqrt(-2 * np.log(u1)) * np.cos(2 * np.pi * u2)


def test_displace_poles(paper_cfg):
    Ap, Bp, Cp = (np.asarray(x) for x in (paper_cfg.plant.Ap, paper_cfg.plant.Bp, paper_cfg.plant.Cp))
    A0, B0, C0, m0 = P.displace_poles(Ap, Bp.reshape(-1, 1), Cp.reshape(1, -1), np.zeros((1, 3)))
    np.testing.assert_allclose(A0[0], Ap, atol=1e-12)  # zero shift: eq. (1) back
    np.testing.assert_allclose(C0[0, 0], Cp, atol=1e-15)
    shifts = np.array([[0.01, -0.02, 0.0005], [0.0, 0.0, 0.001]])
    A, B, C, mx = P.displace_poles(Ap, Bp.reshape(-1, 1), Cp.reshape(1, -1), shifts)
    want = np.sort(np.linalg.eigvals(Ap).real)[None, :] + shifts
    for s in range(2):
        np.testing.assert_allclose(np.sort(np.linalg.eigvals(A[s]).real), np.sort(want[s]), atol=1e-9)
        # the numerator (here the gain 0.0016 on x1) is kept
        np.testing.assert_allclose(tf_numerator(A[s], B[s], C[s]), tf_numerator(Ap, Bp.reshape(-1, 1), Cp.reshape(1, -1)), atol=1e-15)
    assert mx[1] == pytest.approx(0.9992269823798645 + 0.001) and mx[1] > 1.0


def test_jury_agrees_with_eigenvalues_on_random_polynomials():
    rng = np.random.default_rng(0)
    for deg in range(1, 10):
        # half from roots inside, half with one root pushed outside; plus raw random coefficients
        roots = rng.uniform(0.0, 0.98, (300, deg)) * np.exp(1j * rng.uniform(0, np.pi, (300, deg)))
        roots[150:, 0] *= rng.uniform(1.03, 1.5, 150) / np.abs(roots[150:, 0])
        polys = [np.real(np.poly(np.r_[r, np.conj(r)])) for r in roots]
        polys += [rng.normal(size=deg + 1) for _ in range(300)]
        for p in polys:
            want = np.max(np.abs(np.roots(p))) < 1.0
            if abs(np.max(np.abs(np.roots(p))) - 1.0) < 1e-6:
                continue  # too close to the circle to call either way
            assert bool(jury_stable(p)) == want, p


def test_jury_on_closed_loop_matches_spectral_radius(paper_design):
    from ngmpc_jax.stability import closed_loop_matrix
    plant, _, _, d = paper_design
    b = tf_numerator(np.asarray(plant.Ap), np.asarray(plant.Bp), np.asarray(plant.Cp))
    a = np.poly(np.asarray(plant.Ap))
    for g in [1.0, 1.811, 3.0, 4.45, 4.47, 6.0]:
        cp = closed_loop_charpoly(b[None], a[None], *controller_tf(d, g))
        np.testing.assert_allclose(cp[0], np.poly(np.asarray(closed_loop_matrix(plant, d, g))), atol=1e-9)
        rho = np.max(np.abs(np.linalg.eigvals(np.asarray(closed_loop_matrix(plant, d, g)))))
        assert bool(jury_stable(cp)[0]) == (rho < 1.0)


def _mc(tmp_path, devices, name, extra=()):
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
    out = tmp_path / name
    p = subprocess.run([sys.executable, "-m", "ngmpc_cli", "montecarlo", str(PAPER), "--n", "131", "--seed", "5",
                        "--out", str(out), "--no-progress", "--set", "experiment.duration_s=3",
                        "--set", "montecarlo.chunk_size=64", "--set", "montecarlo.envelope_scenarios=20", *extra],
                       capture_output=True, text=True, env=env, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    return out, json.loads((out / "summary.json").read_text())


@pytest.mark.slow  # heavy (the default suite stays under 15 min); .ci/run runs it
def test_montecarlo_same_seed_same_summary_on_1_and_2_devices(tmp_path):
    # 131 scenarios in chunks of at most 64: three of 44 (132 rows, 66 a device on 2 devices), the last one
    # re-running scenario 87, so the overlapping last chunk runs sharded too
    out1, s1 = _mc(tmp_path, 1, "one")
    out2, s2 = _mc(tmp_path, 2, "two")
    assert s1["devices"] == 1 and s2["devices"] == 2
    strip = lambda s: {k: v for k, v in s.items() if k not in ("devices", "timing", "provenance")}  # noqa: E731
    assert json.dumps(strip(s1), sort_keys=True) == json.dumps(strip(s2), sort_keys=True)
    assert (out1 / "scenarios.csv").read_text() == (out2 / "scenarios.csv").read_text()
    # the outputs the issue names
    assert {"summary.json", "scenarios.csv", "histograms.png", "envelope.png", "failures.png"} <= {p.name for p in out1.iterdir()}
    assert s1["n_scenarios"] == 131 and s1["seed"] == 5
    assert set(s1["failures"]) == {"unstable", "not_settled", "non_finite", "overshoot", "constraint_violated", "hunting"}
    for m in ["rise_time_s", "settling_time_s", "overshoot_pct", "steady_state_error_mm", "max_abs_u_pwm"]:
        assert {"p5", "p50", "p95", "mean", "max"} <= set(s1["metrics"][m])
    rows = (out1 / "scenarios.csv").read_text().splitlines()
    assert len(rows) == 132 and rows[0].startswith("scenario,gain,")
    # a different seed gives different scenarios
    _, s3 = _mc(tmp_path, 1, "three", ["--seed", "6"])
    assert s3["metrics"] != s1["metrics"]


@pytest.mark.slow  # 18 s (a Monte Carlo CLI run); the Jury test itself stays in the default suite (test_population)
def test_unstable_scenarios_are_counted(tmp_path):
    # a dominant pole pushed past 1 for every draw: the linear loop fails the Jury test
    _, s = _mc(tmp_path, 1, "unstable", ["--set", "perturbations.pole_shift={dist='uniform', low=0.002, high=0.003}",
                                         "--set", "perturbations.gain=3.0"])
    assert s["failures"]["unstable"] > 0


def test_montecarlo_chunks_score_every_scenario_once_and_run_one_size():
    """Every (n, chunk_size) up to 120 x 40, enumerated: the chunks score 0 .. n - 1 once each, in
    order; all run the same number of scenarios, at most chunk_size, and as few chunks as chunk_size
    allows; each runs the scenarios it scores and at most as many others as there are chunks."""
    from tuning.montecarlo import chunks

    for n in range(1, 121):
        for size in range(1, 41):
            cs = list(chunks(n, size))
            assert len(cs) == -(-n // size)
            assert [i for a, b, _ in cs for i in range(a, b)] == list(range(n))
            runs = {b - f for _, b, f in cs}
            assert len(runs) == 1 and runs.pop() <= size
            assert all(0 <= f <= a < b for a, b, f in cs)
            assert sum(a - f for a, _, f in cs) < len(cs)
    assert list(chunks(0, 5)) == []


def test_montecarlo_with_a_short_last_chunk_equals_one_chunk(paper_cfg):
    """13 scenarios in chunks of at most 5 (three of 5, the last one running 8 .. 12 and scoring
    10 .. 12) give every metric of the same 13 in one chunk, bit for bit."""
    from ngmpc_jax.config import replace
    from ngmpc_jax.design import params_from_config
    from tuning.montecarlo import run_montecarlo

    cfg = replace(paper_cfg, {"experiment.duration_s": 1.5, "tuning.duration_s": None,
                              "montecarlo.envelope_scenarios": 0})
    p = params_from_config(cfg)
    one = run_montecarlo(replace(cfg, {"montecarlo.chunk_size": 13}), p, 13, 4, progress=False)
    three = run_montecarlo(replace(cfg, {"montecarlo.chunk_size": 5}), p, 13, 4, progress=False)
    for name, v in one.metrics.items():
        np.testing.assert_array_equal(three.metrics[name], v, err_msg=name)
    assert np.isfinite(one.metrics["rise_time_s"]).all()


@pytest.mark.parametrize("override,field", [
    ("perturbations.deadzone_extend=-1.0", "perturbations.deadzone_extend"),
    ("perturbations.delay=1.5", "perturbations.delay"),
    ("perturbations.delay={dist='normal', mean=1.0, std=0.5}", "perturbations.delay.dist"),
    ("perturbations.gain={dist='weibull', k=1.0}", "perturbations.gain.dist"),
    ("perturbations.delay={dist='choice', values=[0, 1], p=[1.2, -0.2]}", "perturbations.delay.p[0]"),
    ("perturbations.delay={dist='choice', values=[0, 1], p=[0.5, 0.6]}", "perturbations.delay.p"),
    ("perturbations.stiction={dist='uniform', low=5.0}", "perturbations.stiction.high"),
    ("perturbations.friction=1.0", "perturbations.friction"),
    ("perturbations.end_stops=1", "perturbations.end_stops"),
    ("montecarlo.chunk_size=0", "montecarlo.chunk_size"),
])
def test_bad_perturbations_input(capsys, tmp_path, override, field):
    from ngmpc_cli.main import main
    rc = main(["montecarlo", str(PAPER), "--n", "5", "--out", str(tmp_path / "x"), "--set", override])
    _, err = capsys.readouterr()
    assert rc == 2 and field in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "x").exists()


def test_noise_cosine_polynomial_against_numpy():
    from ngmpc_jax.perturbations import _cos_2pi
    u = np.linspace(1e-6, 1 - 1e-6, 200001).astype(np.float32)
    got = np.asarray(_cos_2pi(jnp.asarray(u)), np.float64)
    np.testing.assert_allclose(got, np.cos(2 * np.pi * u.astype(np.float64)), atol=5e-6)
