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
    out = bench("montecarlo", "--n", 40, "--steps", 50, "--chunk", 16)
    assert out["n_scenarios"] == 40 and out["steps"] == 50 and out["scenarios_per_s"] > 0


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


def test_tuning_benchmark_smoke():
    out = bench("tuning", "--steps", 40, "--repeats", 1, "--restarts", 2)
    assert out["n_params"] == 8 and out["restarts"] == 2 and out["steps"] == 40
    assert out["loss_s"] > 0 and out["forward_s"] > 0 and out["reverse_s"] > 0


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


def test_export_benchmark_smoke():
    out = bench("export", "--repeats", 2, "--verify-repeats", 1)
    for case in out["cases"].values():
        assert case["c_ns_per_step"] > 0 and case["verify_s"] > 0 and case["samples"] >= 1000
