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
