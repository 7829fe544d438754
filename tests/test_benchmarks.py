"""Smoke tests: every benchmark runs with tiny sizes and prints one JSON line (no timing asserted)."""

import json
import subprocess
import sys

import pytest

from .conftest import ROOT


def bench(name, *args):
    p = subprocess.run([sys.executable, "-m", f"benchmarks.{name}", *map(str, args), "--json"],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    lines = p.stdout.strip().splitlines()
    assert len(lines) == 1
    return json.loads(lines[0])


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_rollout_benchmark_smoke(dtype):
    out = bench("rollout", "--batch", 7, "--steps", 30, "--repeats", 1, "--dtype", dtype)
    assert out["batch"] == 7 and out["steps"] == 30 and out["dtype"] == dtype
    assert out["devices"] >= 1 and out["scenario_steps_per_s"] > 0


def test_rollout_benchmark_smoke_n_constrained_3():
    out = bench("rollout", "--batch", 5, "--steps", 40, "--repeats", 1, "--n-constrained", 3)
    assert out["n_constrained"] == 3 and out["scenario_steps_per_s"] > 0


def test_realtime_benchmark_smoke():
    out = bench("realtime", "--steps", 300)
    assert out["steps"] == 300 and 0 < out["p50_us"] <= out["p99_us"] <= out["max_us"]
    assert 0 < out["qp_fraction"] < 1


def test_montecarlo_benchmark_smoke():
    out = bench("montecarlo", "--n", 40, "--steps", 50, "--chunk", 16, "--warm", 0)  # warm: the pinned test
    assert out["n_scenarios"] == 40 and out["steps"] == 50 and out["scenarios_per_s"] > 0


@pytest.mark.slow  # heavy (the default suite stays under 15 min); .ci/run runs it
def test_montecarlo_batch_script(tmp_path):
    cfgs = tmp_path / "cfgs"
    cfgs.mkdir()
    text = (ROOT / "configs" / "paper.toml").read_text()
    (cfgs / "nominal.toml").write_text(text)
    (cfgs / "heavy.toml").write_text(text.replace('gain = {dist = "uniform", low = 0.75, high = 1.15}',
                                                  'gain = {dist = "uniform", low = 0.5, high = 0.7}'))
    (cfgs / "broken.toml").write_text(text.replace("R = 0.1 ", "R = -0.1 "))
    out = tmp_path / "out"
    p = subprocess.run([sys.executable, "scripts/montecarlo_batch.py", str(cfgs), "--n", "20", "--out", str(out),
                        "--controllers", "cmpc"], cwd=ROOT, capture_output=True, text=True, timeout=600,
                       env={**__import__("os").environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=1"})
    assert p.returncode == 2  # broken.toml is reported and skipped
    assert "broken.toml" in p.stderr and "mpc.R" in p.stderr
    rows = (out / "comparison.csv").read_text().splitlines()
    assert rows[0].startswith("config,controller") and len(rows) == 3
    assert (out / "heavy" / "cmpc" / "summary.json").exists()


@pytest.mark.slow  # heavy (the default suite stays under 15 min); .ci/run runs it
def test_tuning_benchmark_smoke():
    out = bench("tuning", "--steps", 40, "--repeats", 1, "--restarts", 2)
    assert out["n_params"] == 8 and out["restarts"] == 2 and out["steps"] == 40
    assert out["loss_s"] > 0 and out["forward_s"] > 0 and out["reverse_s"] > 0


@pytest.mark.slow   # 54 s: the batch script over three configs (the CLI tune test covers the tuner itself)
def test_tune_batch_script(tmp_path):
    cfgs = tmp_path / "cfgs"
    cfgs.mkdir()
    text = (ROOT / "configs" / "paper.toml").read_text()
    (cfgs / "nominal.toml").write_text(text)
    (cfgs / "broken.toml").write_text(text.replace("R = 0.1 ", "R = -0.1 "))
    out = tmp_path / "out"
    sets = ["experiment.duration_s=1.0", "tuning.steps=3", "tuning.n_plants=1", "tuning.holdout_n=4",
            "tuning.restarts=1", "montecarlo.envelope_scenarios=2"]
    p = subprocess.run([sys.executable, "scripts/tune_batch.py", str(cfgs), "--out", str(out),
                        *[a for s in sets for a in ("--set", s)]], cwd=ROOT, capture_output=True, text=True,
                       timeout=600)
    assert p.returncode == 2 and "broken.toml" in p.stderr and "mpc.R" in p.stderr
    rows = (out / "comparison.csv").read_text().splitlines()
    assert rows[0].startswith("config,objective_start,objective_tuned") and len(rows) == 2
    assert (out / "nominal" / "tuned.toml").exists() and (out / "nominal" / "report.md").exists()


@pytest.mark.slow  # heavy (the default suite stays under 15 min); .ci/run runs it
def test_export_benchmark_smoke():
    out = bench("export", "--repeats", 2, "--verify-repeats", 1)
    for case in out["cases"].values():
        assert case["c_ns_per_step"] > 0 and case["verify_s"] > 0 and case["samples"] >= 1000


# (rel, abs) per metric: float64 to rounding; float32 to its resolution at r <= 200 mm
# (e_ss and peak-to-peak are differences of ~1e-3 mm between numbers of ~100 mm).
_C_TOL = {"float64": {"rise_time_s": (1e-9, 1e-12), "settling_time_s": (1e-12, 1e-12), "overshoot_pct": (1e-9, 1e-10),
                      "steady_state_error_mm": (0, 1e-8), "max_abs_u_pwm": (1e-9, 0), "peak_to_peak_mm": (0, 1e-8)},
          "float32": {"rise_time_s": (1e-5, 1e-6), "settling_time_s": (1e-6, 1e-7), "overshoot_pct": (0, 1e-3),
                      "steady_state_error_mm": (0, 1e-4), "max_abs_u_pwm": (1e-6, 0), "peak_to_peak_mm": (0, 2e-4)}}


@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("dense", [False, True])
def test_c_loop_matches_the_jax_rollout_per_scenario(dtype, dense):
    """The C yardstick computes the same loop: every exact metric of every scenario equals the
    JAX rollout's (same controller dtype, float64 plant in both), and gcc vectorised its
    per-scenario loop, cosh included (a loop that calls a scalar cosh is not vectorised)."""
    import numpy as np

    import ngmpc_jax as ng
    from benchmarks.c_loop import METRICS, run_c_loop

    B, T = 40, 300
    out = run_c_loop(str(ROOT / "configs" / "paper.toml"), B, T, 1, dtype, dense, per_scenario=True)
    assert out["vectorised"] and out["vector_bytes"] >= 16, out["gcc_vec_report"]
    assert out["simd_cosh"], "the binary calls no libmvec cosh"
    cfg = ng.load_config(ROOT / "configs" / "paper.toml")
    dist = np.linspace(5.0, cfg.plant.stroke_mm, B)
    r = ng.rollout(ng.LoopSpec.from_config(cfg, steps=T, smooth=False, dtype=dtype), ng.params_from_config(cfg),
                   dist, ng.plant_from_config(cfg.plant))
    for name in METRICS:
        want = np.asarray(getattr(r.metrics, name), np.float64)
        rel, abs_ = _C_TOL[dtype][name]
        np.testing.assert_allclose(out["metrics"][name], want, rtol=rel, atol=abs_, equal_nan=True, err_msg=name)
    assert np.isnan(r.metrics.settling_time_s).sum() < B  # the comparison is not all-nan
    assert np.ptp(out["metrics"]["overshoot_pct"]) > 0


def test_c_loop_benchmark_cli():
    """The CLI prints one JSON line whose batch means equal the JAX rollout's and which says
    the loop was vectorised."""
    import numpy as np

    import ngmpc_jax as ng

    out = bench("c_loop", "--batch", 40, "--steps", 300, "--repeats", 1, "--dtype", "float64")
    assert out["vectorised"] and out["simd_cosh"] and out["dtype"] == "float64" and not out["dense"]
    cfg = ng.load_config(ROOT / "configs" / "paper.toml")
    dist = np.linspace(5.0, cfg.plant.stroke_mm, 40)
    r = ng.rollout(ng.LoopSpec.from_config(cfg, steps=300, smooth=False, dtype="float64"), ng.params_from_config(cfg),
                   dist, ng.plant_from_config(cfg.plant))
    ts = np.asarray(r.metrics.settling_time_s)
    assert out["mean_overshoot_pct"] == pytest.approx(float(np.mean(r.metrics.overshoot_pct)), rel=1e-9)
    assert out["mean_settling_s"] == pytest.approx(float(np.mean(np.where(np.isnan(ts), -1.0, ts))), rel=1e-12)
    assert out["scenario_steps_per_s"] > 0 and out["threads"] >= 1 and len(out["times_s"]) == 1


def test_loop_profile_smoke():
    out = bench("loop_profile", "--batch", 16, "--steps", 10)
    assert out["kernels_per_sample"] >= 1 and out["ops_per_scenario_step"] >= out["kernels_per_sample"]
    assert len(out["ops_per_kernel"]) == out["kernels_per_sample"]
    # Not a timing: the law computed once per sample (_soa.computed_once), not once per kernel.
    # 237 on jax 0.10.2's CPU backend (278 counting the kernels' scalar reads of the gains, as the
    # count did until 2026-12-25); 795 on that count when every observer kernel recomputed it.
    if out["backend"] == "cpu":
        assert out["ops_per_scenario_step"] < 400, out["ops_per_kernel"]
    assert out["inner_loops"] == []  # n_constrained 1: the clip, no loop inside the scan


def test_loop_profile_of_the_population_evaluator():
    # Not a timing: in the population's program (candidates vmap-ed over scenarios that share their
    # references) the law is computed once per candidate-scenario-step too. 1601 on jax 0.10.2's CPU
    # backend when computed_once's `one` came from the reference (XLA turned x / one into
    # x * (1 / one), and each plant-state kernel recomputed the law); 499 with it from x's bits
    # (458 without the kernels' scalar reads of the gains, the count since 2026-12-25).
    out = bench("loop_profile", "--population", 4)
    assert out["population"] == 4 and out["kernels_per_sample"] >= 1
    if out["backend"] == "cpu":
        assert out["ops_per_scenario_step"] < 800, out["ops_per_kernel"]


def test_loop_profile_reports_the_qp_search_inside_the_scan():
    out = bench("loop_profile", "--batch", 16, "--steps", 10, "--n-constrained", 3)
    # the QP's run-at-most-once loop (the enumeration of its 27 active sets), the loop that runs the
    # search for the instances the enumeration leaves, and the search
    assert out["n_constrained"] == 3 and [x["depth"] for x in out["inner_loops"]] == [1, 2, 3], out["inner_loops"]
    assert all(x["kernels_per_sample"] >= 1 and x["ops_per_scenario_step"] >= x["kernels_per_sample"]
               for x in out["inner_loops"])
    if out["backend"] == "cpu":
        # What runs at every sample: 502 on jax 0.10.2's CPU backend (411 without the kernels' scalar
        # reads of the gains, the count since 2026-12-25); 634 on the old count when XLA hoisted the
        # bounds' arithmetic out of the run-at-most-once loop (868 with the enumeration's bounds too).
        assert out["ops_per_scenario_step"] < 600, out["ops_per_kernel"]


def test_numpy_loop_benchmark_smoke():
    out = bench("numpy_loop", "--steps", 60)
    assert out["steps"] == 60 and out["steps_per_s"] > 0 and 0 < out["qp_fraction"] < 1


@pytest.mark.slow  # heavy (the default suite stays under 15 min); .ci/run runs it
def test_gradient_benchmark_smoke():
    out = bench("gradient", "--scenarios", 6, "--steps", 40, "--repeats", 1)
    assert out["n_params"] == 8 and out["loss_s"] > 0 and out["reverse_peak_rss_mb"] > 0
    assert out["central_differences_over_loss"] == 16
    # the ratio is the median of alternated rounds in one process, each a gradient time over an objective time
    rounds = out["reverse_over_loss_rounds"]
    assert len(rounds) == 1 and out["reverse_over_loss"] == rounds[0] > 0


@pytest.mark.slow  # heavy (the default suite stays under 15 min); .ci/run runs it
def test_compile_benchmark_smoke():
    out = bench("compile")
    assert out["rollout_compile_s"] > 0 and out["tuning_step_compile_s"] > 0


def test_report_page_from_results(tmp_path):
    """The report's page and targets from synthetic results (each benchmark has its own smoke test)."""
    from benchmarks import report

    m = {"processor": "x", "machine": "x86_64", "cpu_count": 2, "backend": "cpu", "devices": 2, "python": "3", "jax": "0"}
    roll = lambda v, nc=1: {**m, "scenario_steps_per_s": v, "batch": 16384, "steps": 2000, "command": "c"}  # noqa: E731
    r = {"rollout_f32": roll(2e8), "rollout_f32_small": {**roll(5e7), "batch": 1024, "devices": 2, "command": "small"},
         "rollout_f64": roll(1e8), "rollout_f32_smooth": roll(1.5e8), "rollout_nc3": roll(4e7),
         "c_loop": {**roll(4e8), "threads": 2, "vectorised": True, "vector_bytes": 64, "simd_cosh": ["_ZGVeN16v_coshf"],
                    "state_bytes_per_scenario_step": 164, "block": 256},
         "c_loop_f64": {**roll(2e8), "threads": 2, "vectorised": True, "vector_bytes": 64, "simd_cosh": ["_ZGVeN8v_cosh"]},
         "numpy_loop": {"steps_per_s": 2e4, "command": "c"},
         "gradient": {"batch": 4096, "steps": 2000, "n_params": 8, "checkpoint_every": 10, "loss_s": 0.2, "reverse_s": 0.7,
                      "forward_s": 1.5, "loss_peak_rss_mb": 400, "reverse_peak_rss_mb": 900, "forward_peak_rss_mb": 600,
                      "reverse_over_loss": 3.5, "reverse_over_loss_rounds": [3.0, 3.5, 4.25], "forward_over_loss": 7.5,
                      "central_differences_over_loss": 16, "command": "c"},
         "montecarlo_1": {"scenario_steps_per_s": 3e7, "warm_scenario_steps_per_s": 4e7, "command": "c", "devices": 1,
                          "cores": 2},
         "montecarlo_1_core": {"scenario_steps_per_s": 2e7, "warm_scenario_steps_per_s": 2.5e7, "command": "c1",
                               "devices": 1, "cores": 1},
         "montecarlo_all": {"scenario_steps_per_s": 5e7, "warm_scenario_steps_per_s": 5e7, "command": "c", "devices": 2},
         "montecarlo_physics": {"scenario_steps_per_s": 9e5, "command": "c", "devices": 2},
         "realtime": {"p50_us": 20.0, "p99_us": 90.0, "n_constrained": 3, "qp_fraction": 0.2, "command": "c"},
         "export": {"cases": {"a": {"c_ns_per_step": 30.0, "c_p50_ns": 40.0, "c_p99_ns": 900.0, "verify_s": 0.03}},
                    "command": "c"},
         "compile": {"rollout_compile_s": 1.5, "tuning_step_compile_s": 5.0, "command": "c"},
         "tuning": {"batch": 99, "restarts": 4, "loss_s": 0.04, "reverse_s": 0.15, "forward_s": 0.3,
                    "reverse_over_loss": 3.7, "forward_over_loss": 7.5, "command": "c"},
         "profile": {"kernels_per_sample": 28, "ops_per_scenario_step": 278, "bytes_per_scenario_step": 656,
                     "command": "lp"}}
    t = {name: (v, ok) for name, v, _, ok, _ in report.targets(r)}
    # Monte Carlo's device ratio in both forms, and its ceiling on this machine from the one-core run:
    # 2 devices x 2.5e7 (one core, warm) / 4e7 (one device, warm) = 1.25
    assert t["Monte Carlo, 2 devices / 1 device, compile included"] == (pytest.approx(5 / 3), False)
    assert t["Monte Carlo, 2 devices / 1 device, warm"] == (1.25, False)
    assert report._why(r, "Monte Carlo, 2 devices / 1 device, warm").count("**1.25x**") == 1
    assert "**1.33x**" in report._why(r, "Monte Carlo, 2 devices / 1 device, compile included")  # 2 x 2e7 / 3e7
    # the rollout's miss in bytes: 656 B per scenario-step against the C loop's 164, i.e. 4.0x
    why = report._why(r, "rollout / vectorised C loop (B 16384, T 2000, n_c 1, float32 both)")
    assert "656 bytes" in why and "4.0x the C loop's bytes" in why and "131 GB/s" in why  # 656 x 2e8
    # and on a small batch: 512 scenarios per device, 512 x 656 B = 328 KB per sample, 5e7 / 2e8 = 0.25x;
    # time per sample on a device: 512 / 2.5e7 = 20.48 us and 8192 / 1e8 = 81.92 us, so (81.92 - 20.48) /
    # (8192 - 512) = 8.0 ns per scenario and 20.48 - 512 x 8.0 ns = 16.4 us per sample (0.59 us for each of
    # 28 kernels, 20 % of the large batch's sample); the C loop: 2 threads / 4e8 = 5.0 ns, so 1.6x
    assert "With 512 scenarios per device (328 KB per sample; `small`) it ran at 5e+07" in why and "0.25x" in why
    assert "a sample costs 16.4 us on a device whatever its batch (0.59 us a kernel; 20 %" in why
    assert "and 8.0 ns per scenario, **1.6x** the C loop's 5.0 ns per scenario on one thread" in why
    assert t["rollout / NumPy + piqp loop, per scenario-step"] == (1e4, True)
    assert t["rollout n_c 3 / rollout n_c 1"] == (0.2, False)
    assert t["Monte Carlo with the physics plant (scenario-steps/s)"] == (9e5, False)
    page = tmp_path / "performance.md"
    report.write_page(r, page, tmp_path / "p.png")
    text = page.read_text()
    assert "| rollout n_c 3 / rollout n_c 1 | 0.2 | >= 0.25 | **no** | the same rollout with the clip (n_c 1) |" in text
    assert "Generated by" in text and "performance-history.md" in text
    assert "| rollout / vectorised C loop (B 16384, T 2000, n_c 1, float32 both) | 0.5 | >= 0.5 | yes | `c_loop`: the same loop in C, float32, vectorised" in text
    assert "| rollout / vectorised C loop (B 16384, T 2000, n_c 1, float64 both) | 0.5 | >= 0.5 | yes | `c_loop_f64`: the same loop in C, float64, vectorised" in text
    # a missed target says why, with this run's numbers; a met one is not listed
    assert ("- **Monte Carlo, 2 devices / 1 device, warm**: 1.25, wanted >= 1.8. One device ran 4e+07 scenario-steps/s "
            "on all 2 cores and 2.5e+07 pinned to one (`c1`): it already takes 1.60x a core's rate") in text
    # a one-core result that was not pinned says nothing it cannot back
    unpinned = {**r, "montecarlo_1_core": {**r["montecarlo_1_core"], "cores": 2}}
    assert report._why(unpinned, "Monte Carlo, 2 devices / 1 device, warm") == ""
    # the gradient's text compares the timed ratio with the profile's, whatever they are
    g = {"command": "g", "objective": {"ops_per_scenario_step": 446.0, "kernels_per_sample": 28.0},
         "gradient": {"ops_per_scenario_step": 1863.0, "kernels_per_sample": 165.1}, "ops_ratio": 4.18,
         "kernels_ratio": 5.90, "bytes_ratio": 5.14, "checkpoint_every": 10}
    for timed, where in ((4.5, "between the two"), (4.1, "below both"), (6.2, "above both")):
        rr = {**r, "profile_gradient": g, "gradient": {**r["gradient"], "reverse_over_loss": timed}}
        assert f"The timed ratio, {timed:.2f}x, is {where}." in report._why(rr, "reverse-mode gradient / objective")
    rr = {**r, "profile_gradient": {**g, "checkpoint_every": 0}}
    assert "every 0 samples" not in report._why(rr, "reverse-mode gradient / objective")
    assert "- **rollout / vectorised C loop" not in text
    # each ratio says its yardstick: float64 rollout against the float64 C loop
    assert "| JAX rollout, float64, n_c 1 | 1e+08 | 5,000x | 0.50x |" in text
    assert "| vectorised C, float64, 2 OpenMP threads | 2e+08 | 10,000x | 1.00x |" in text
    # the reverse row's ratio is the alternated rounds' median, not reverse_s / loss_s (0.7 / 0.2), and says so
    assert "| reverse | 0.700 | 3.50x | 900 |" in text and "median of 3 rounds" in text and "(3.00x to 4.25x)" in text


def test_montecarlo_benchmark_pinned_and_warm():
    out = bench("montecarlo", "--n", 24, "--steps", 30, "--chunk", 16, "--devices", 1, "--cores", 1)
    assert out["cores"] == 1 and out["devices"] == 1
    assert out["warm_s"] > 0 and out["warm_scenario_steps_per_s"] == pytest.approx(24 * 30 / out["warm_s"])


def test_c_loop_state_bytes_match_its_source():
    """The C loop's memory traffic per scenario-step, from the arrays its generated loop reads and writes."""
    import re

    from benchmarks import c_loop

    src = c_loop.source("configs/paper.toml", 100, "float32")
    sig = src[src.index("static void loop("):src.index(") {", src.index("static void loop("))]
    body = src[src.index("MAIN_LOOP_BEGIN"):src.index("MAIN_LOOP_END")]
    params = {m.group(2): ("const" in m.group(1), m.group(1).split()[-1])
              for m in re.finditer(r"((?:const )?\w+) \*restrict (\w+)", sig)}
    arrays = {name for name in params if name not in ("cm", "cd")}   # the design's, read before the loop
    listed = {name: (t, mode) for t, d in c_loop.ARRAYS.items() for name, mode in d.items()}
    assert set(listed) == arrays
    for name in arrays:
        const, ctype = params[name]
        written = re.search(rf"\b{name}\[j\] (\+)?= ", body) is not None
        assert listed[name][1] == ("r" if const else "rw") == ("rw" if written else "r"), name
        assert {"double": "double", "real": "real", "int": "int"}[listed[name][0]] == ctype, name
    # 3 doubles, 14 floats (13 read and written, r read), one int, each read and written 8 / 4 / 4 bytes
    assert c_loop.state_bytes("float32") == 3 * 16 + 13 * 8 + 4 + 8 == 164
    assert c_loop.state_bytes("float64") == 3 * 16 + 13 * 16 + 8 + 8 == 272


def test_loop_profile_counts_the_bytes_of_a_known_body():
    """Kernels, ops and bytes per scenario of a hand-written HLO while body (batch 1032)."""
    from benchmarks import loop_profile

    hlo = """
%fused_a (p0: f32[1032], p1: f64[1032]) -> f32[1032] {
  %p0 = f32[1032]{0} parameter(0)
  %p1 = f64[1032]{0} parameter(1)
  %c = f64[1032]{0} convert(%p0)
  %m = f64[1032]{0} multiply(%c, %p1)
  ROOT %r = f32[1032]{0} convert(%m)
}
%fused_b (q0: f32[1032], q1: f32[4,4]) -> f32[1032] {
  %q0 = f32[1032]{0} parameter(0)
  %q1 = f32[4,4]{1,0} parameter(1)
  %g = f32[1,1]{1,0} slice(%q1), slice={[0:1], [0:1]}
  %k = f32[] constant(2)
  %b = f32[1032]{0} broadcast(%k), dimensions={}
  ROOT %s = f32[1032]{0} add(%q0, %b)
}
%body (arg: (f32[1032], f64[1032], f32[4,4])) -> (f32[1032], f64[1032], f32[4,4]) {
  %arg = (f32[1032]{0}, f64[1032]{0}, f32[4,4]{1,0}) parameter(0)
  %x = f32[1032]{0} get-tuple-element(%arg), index=0
  %y = f64[1032]{0} get-tuple-element(%arg), index=1
  %w = f32[4,4]{1,0} get-tuple-element(%arg), index=2
  %ka = f32[1032]{0} fusion(%x, %y), kind=kLoop, calls=%fused_a
  %kb = f32[1032]{0} fusion(%ka, %w), kind=kLoop, calls=%fused_b
  %cp = f64[1032]{0} copy(%y)
  ROOT %t = (f32[1032]{0}, f64[1032]{0}, f32[4,4]{1,0}) tuple(%kb, %cp, %w)
}
"""
    st = loop_profile._body_stats(loop_profile._computations(hlo), "body")
    assert st["kernels_per_sample"] == 2 and st["copies_per_sample"] == 1
    # kernel a: convert, multiply, convert; kernel b: add (constants, broadcasts and the scalar slice of
    # the 4x4 matrix are not per-scenario work)
    assert st["ops_per_kernel"] == [3, 1] and st["ops_per_scenario_step"] == 4
    # a: 4 + 8 in, 4 out; b: 4 in (the 4x4 matrix is not per scenario), 4 out; the copy: 8 read, 8 written
    assert st["bytes_per_scenario_step"] == (4 + 8 + 4) + (4 + 4) + 16 == 40

    # A reverse pass's body: a residual stored into a (10, B) stack in place, another read from a stack
    # one sample at a time, a two-output kernel, a (10, B) copy, and the design's own kernel.
    hlo = """
%store (s0: f64[10,1032], s1: s64[], s2: f64[1032]) -> f64[10,1032] {
  %s0 = f64[10,1032]{1,0} parameter(0)
  %s1 = s64[] parameter(1)
  %s2 = f64[1032]{0} parameter(2)
  %n = f64[1032]{0} negate(%s2)
  %bc = f64[1,1032]{1,0} bitcast(%n)
  %z = s64[] constant(0)
  ROOT %u = f64[10,1032]{1,0} dynamic-update-slice(%s0, %bc, %s1, %z)
}
%load (l0: f64[10,1032], l1: s64[], l2: f32[1032]) -> f32[1032] {
  %l0 = f64[10,1032]{1,0} parameter(0)
  %l1 = s64[] parameter(1)
  %z = s64[] constant(0)
  %ds = f64[1,1032]{1,0} dynamic-slice(%l0, %l1, %z), dynamic_slice_sizes={1,1032}
  %bc = f64[1032]{0} bitcast(%ds)
  %cv = f32[1032]{0} convert(%bc)
  %l2 = f32[1032]{0} parameter(2)
  ROOT %m = f32[1032]{0} multiply(%cv, %l2)
}
%two (t0: f32[1032]) -> (f32[1032], pred[1032]) {
  %t0 = f32[1032]{0} parameter(0)
  %a = f32[1032]{0} abs(%t0)
  %k = f32[] constant(1)
  %kb = f32[1032]{0} broadcast(%k), dimensions={}
  %c = pred[1032]{0} compare(%a, %kb), direction=GT
  ROOT %t = (f32[1032]{0}, pred[1032]{0}) tuple(%a, %c)
}
%design (d0: f64[4,4]) -> f64[4,4] {
  %d0 = f64[4,4]{1,0} parameter(0)
  ROOT %dd = f64[4,4]{1,0} add(%d0, %d0)
}
%rev (arg: (s64[], f64[10,1032], f64[1032], f32[1032], f64[4,4])) -> (s64[], f64[10,1032], f64[1032], f32[1032], f64[4,4]) {
  %arg = (s64[], f64[10,1032]{1,0}, f64[1032]{0}, f32[1032]{0}, f64[4,4]{1,0}) parameter(0)
  %i = s64[] get-tuple-element(%arg), index=0
  %buf = f64[10,1032]{1,0} get-tuple-element(%arg), index=1
  %x = f64[1032]{0} get-tuple-element(%arg), index=2
  %y = f32[1032]{0} get-tuple-element(%arg), index=3
  %w = f64[4,4]{1,0} get-tuple-element(%arg), index=4
  %st = f64[10,1032]{1,0} fusion(%buf, %i, %x), kind=kLoop, calls=%store
  %ld = f32[1032]{0} fusion(%buf, %i, %y), kind=kLoop, calls=%load
  %tw = (f32[1032]{0}, pred[1032]{0}) fusion(%ld), kind=kLoop, calls=%two
  %cp = f64[10,1032]{1,0} copy(%st)
  %dz = f64[4,4]{1,0} fusion(%w), kind=kLoop, calls=%design
  ROOT %r = (s64[], f64[10,1032]{1,0}, f64[1032]{0}, f32[1032]{0}, f64[4,4]{1,0}) tuple(%i, %cp, %x, %ld, %dz)
}
"""
    st = loop_profile._body_stats(loop_profile._computations(hlo), "rev", 1032)
    # three kernels touch the scenarios (the design's does not); store: negate and the sample's store;
    # load: the sample's load, convert, multiply; two: abs, compare (its tuple is not work)
    assert st["kernels_per_sample"] == 3 and st["ops_per_kernel"] == [2, 3, 2] and st["copies_per_sample"] == 1
    # store: x read (8), one sample written (8), its stack not read (updated in place);
    # load: one sample of the stack read (8), y read (4), 4 written; two: 4 read, 4 + 1 written;
    # the (10, B) copy: 80 read, 80 written
    assert st["bytes_per_scenario_step"] == (8 + 8) + (8 + 4 + 4) + (4 + 5) + 160 == 201


def test_loop_profile_of_the_gradient():
    out = bench("loop_profile", "--gradient", "--scenarios", 12, "--steps", 40)
    o, g = out["objective"], out["gradient"]
    assert out["checkpoint_every"] == 10 and out["steps"] == 40
    # the scans over the 4 blocks (once per block: 0.1 per sample) and the loops of 10 inside them (once
    # per sample); the design's loops (Laguerre recursions of N 4, the horizon's 20) hold no scenario
    assert sorted({x["passes_per_sample"] for x in out["gradient_loops"]}) == [0.1, 1.0]
    total = sum(x["passes_per_sample"] * x["ops_per_scenario_step"] for x in out["gradient_loops"])
    assert g["ops_per_scenario_step"] == pytest.approx(total)
    assert out["ops_ratio"] == pytest.approx(g["ops_per_scenario_step"] / o["ops_per_scenario_step"])
    # reverse mode runs the forward body at least twice (the stored blocks, then recomputed) and a transpose
    assert out["ops_ratio"] > 2 and out["kernels_ratio"] > 2
