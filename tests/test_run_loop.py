"""``ngmpc run-loop``: the verified gains at a fixed rate against a simulated rig in another process
(UDP on 127.0.0.1), its log in the format of ``ngmpc compare`` (``ngmpc_jax.logs``) and its timing.

References: the linear plant driven by the logged commands (NumPy, independent of the rig), the
real-time controller replayed offline on the logged measurements, and a hand-written CSV.
"""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from ngmpc_jax.gainfile import controller_from_document
from ngmpc_jax.logs import STEPS_COLUMNS, LogError, read_steps_csv, steps_csv_text, write_steps_csv

from .conftest import PAPER, ROOT


@pytest.fixture(scope="module")
def gains(tmp_path_factory):
    out = tmp_path_factory.mktemp("gains") / "bundle"
    p = subprocess.run([sys.executable, "-m", "ngmpc_cli", "export", str(PAPER), "--set", "mpc.n_constrained=3",
                        "--set", "mpc.du_min=-40.0", "--set", "mpc.du_max=40.0", "--out", str(out)],
                       capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    return out / "gains.json"


def _run_loop(gains, out, *extra, timeout=600):
    return subprocess.run([sys.executable, "-m", "ngmpc_cli", "run-loop", str(gains), "--out", str(out), *extra],
                          capture_output=True, text=True, cwd=ROOT, timeout=timeout)


def _fifo_allowed() -> bool:
    try:
        old = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, old[0], old[1])
        return True
    except (AttributeError, OSError):
        return False


def _check_log(gains, out):
    doc = json.loads(gains.read_text())
    run = json.loads((out / "run.json").read_text())
    exps = read_steps_csv(out / "steps.csv")
    # the log round-trips through the reader and the writer, byte for byte
    assert steps_csv_text(exps) == (out / "steps.csv").read_text()
    Ap, Bp, Cp = (np.asarray(doc["plant"][k], np.float64) for k in ("Ap", "Bp", "Cp"))
    ctl = controller_from_document(doc, "piqp")
    t = run["timing"]
    assert t["samples"] == sum(e["time_s"].size for e in exps.values())
    for name, e in exps.items():
        assert name.startswith("step_") and np.all(e["r_mm"] == e["r_mm"][0])
        np.testing.assert_allclose(e["time_s"], np.arange(e["time_s"].size) * doc["sample_time_s"], rtol=0, atol=1e-12)
        # y is the identified plant, from rest, driven by the logged u (whatever the deadlines did)
        x = np.zeros(Ap.shape[0])
        for y, u in zip(e["y_mm"], e["u_pwm"]):
            assert abs(y - Cp @ x) <= 1e-9
            x = Ap @ x + Bp * u
        assert np.all(np.abs(e["u_pwm"]) <= 255.0)
        if t["deadline_misses"] == 0:   # then u is the controller's answer to each logged sample
            ctl.reset(e["y_mm"][0], 0.0)   # as the controller process does on RESET
            u = [ctl.step(y, r) for y, r in zip(e["y_mm"], e["r_mm"])]
            np.testing.assert_allclose(u, e["u_pwm"], rtol=0, atol=1e-9)
    return run, exps


def test_run_loop_linear_plant_log_round_trips_and_matches_the_plant_and_the_controller(gains, tmp_path):
    out = tmp_path / "run"
    p = _run_loop(gains, out, "--duration", "3", "--experiment", "1.5", "--no-progress")
    assert p.returncode == 0, p.stderr
    assert "deadline misses" in p.stdout and "p99" in p.stdout and "jitter" in p.stdout
    run, exps = _check_log(gains, out)
    assert list(exps) == ["step_50mm", "step_100mm"]
    t = run["timing"]
    assert t["samples"] == 300 and t["period_s"] == 0.01 and abs(t["mean_period_s"] - 0.01) < 1e-4
    for key in ("period_jitter_us", "round_trip_us", "controller_step_us", "sample_lateness_us"):
        assert t[key]["p50"] <= t[key]["p99"] <= t[key]["max"]
    # A loaded machine misses some (17 of 300 with the slow pass running beside the suite on 2 cores):
    # this catches a loop that keeps no period at all; how few it misses is for a quiet machine.
    assert t["deadline_misses"] <= 60 and t["miss_rate"] == t["deadline_misses"] / t["samples"], t
    assert run["controller"]["jax_imported"] is False and run["controller"]["samples"] >= 300
    assert exps["step_100mm"]["y_mm"][-1] > 60.0   # it moved towards the reference


def test_run_loop_physics_plant(gains, tmp_path):
    out = tmp_path / "run"
    p = _run_loop(gains, out, "--plant", "physics", "--duration", "2", "--no-progress")
    assert p.returncode == 0, p.stderr
    exps = read_steps_csv(out / "steps.csv")
    e = exps["step_50mm"]
    assert e["y_mm"].size == 200 and np.all(np.isfinite(e["y_mm"])) and np.all(np.abs(e["u_pwm"]) <= 255)
    assert e["y_mm"][-1] > 10.0
    assert json.loads((out / "run.json").read_text())["plant"] == "physics"


@pytest.mark.slow
def test_run_loop_holds_10_ms_for_60_s(gains, tmp_path):
    out = tmp_path / "run"
    extra = ["--priority", "10"] if _fifo_allowed() else []
    p = _run_loop(gains, out, "--duration", "60", *extra, timeout=900)
    assert p.returncode == 0, p.stderr
    assert "s of 60 s" in p.stderr   # progress lines
    run, exps = _check_log(gains, out)
    t = run["timing"]
    print(p.stdout, json.dumps(t))
    assert t["samples"] == 6000 and list(exps) == ["step_50mm", "step_100mm", "step_150mm"]
    assert abs(t["mean_period_s"] - 0.01) < 1e-5
    # Deadline misses depend on what else the machine runs, so the figures go to docs/deploy.md (measured
    # quiet: 0 of 6000); here only a loop that cannot keep its period at all fails. (A CI rehearsal right
    # after the 10^5 QP check missed 39 of 6000, 0.65 %, with a priority of 10.)
    assert t["miss_rate"] <= 0.05, t
    assert t["period_jitter_us"]["p99"] is not None


@pytest.mark.parametrize("args, message", [
    (["--duration", "0"], "--duration must be in"),
    (["--duration", "nan"], "--duration must be in"),
    (["--experiment", "-1"], "--experiment must be in"),
    (["--priority", "0"], "--priority must be in"),
])
def test_run_loop_refuses_bad_flags_in_one_line(gains, tmp_path, args, message):
    out = tmp_path / "run"
    p = _run_loop(gains, out, *args)
    assert p.returncode == 2 and message in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert not out.exists()


def test_run_loop_refuses_a_bad_gain_file_in_one_line(gains, tmp_path):
    bad = tmp_path / "gains.json"
    doc = json.loads(gains.read_text())
    doc["mpc"]["R"] *= 2   # checksum no longer matches
    bad.write_text(json.dumps(doc))
    for f, message in ((bad, "sha256 does not match"), (tmp_path / "none.json", "no such gain file")):
        out = tmp_path / "run"
        p = _run_loop(f, out)
        assert p.returncode == 2 and message in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
        assert "Traceback" not in p.stderr and not out.exists()


# ----------------------------------------------------------------------------------------
# The log format (ngmpc_jax.logs), which ngmpc compare reads
# ----------------------------------------------------------------------------------------


def test_steps_csv_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    exps = {f"e{i}": {"time_s": np.cumsum(rng.uniform(0.001, 0.02, 50)), "r_mm": rng.normal(0, 100, 50),
                      "y_mm": rng.normal(0, 1e-7, 50), "u_pwm": rng.uniform(-255, 255, 50)} for i in range(3)}
    f = tmp_path / "steps.csv"
    write_steps_csv(f, exps)
    assert f.read_text().splitlines()[0] == ",".join(STEPS_COLUMNS)
    back = read_steps_csv(f)
    assert list(back) == list(exps)
    for k in exps:
        for c in STEPS_COLUMNS[1:]:
            np.testing.assert_array_equal(back[k][c], exps[k][c])


def test_steps_csv_reads_a_hand_written_file(tmp_path):
    f = tmp_path / "m.csv"
    f.write_text("experiment,time_s,r_mm,y_mm,u_pwm\r\nrig 1,0,50,0.0,255\r\nrig 1,0.01,50,0.5,255\r\n\r\n"
                 "rig 2,0,100,1e-3,-3.5\r\n")
    back = read_steps_csv(f)
    assert list(back) == ["rig 1", "rig 2"] and back["rig 1"]["y_mm"].tolist() == [0.0, 0.5]
    assert back["rig 2"]["u_pwm"].tolist() == [-3.5]


@pytest.mark.parametrize("text, message", [
    ("", "empty"),
    ("experiment,time,r_mm,y_mm,u_pwm\n", "line 1: the header must be"),
    ("experiment,time_s,r_mm,y_mm,u_pwm\n", "no samples"),
    ("experiment,time_s,r_mm,y_mm,u_pwm\na,0,1,2\n", "line 2: 4 fields"),
    ("experiment,time_s,r_mm,y_mm,u_pwm\na,0,1,x,3\n", "line 2: y_mm 'x' is not a number"),
    ("experiment,time_s,r_mm,y_mm,u_pwm\na,0,1,nan,3\n", "line 2: y_mm must be finite"),
    ("experiment,time_s,r_mm,y_mm,u_pwm\na,0,1,2,3\na,0,1,2,3\n", "line 3: time_s 0.0 does not increase"),
    ("experiment,time_s,r_mm,y_mm,u_pwm\na,0,1,2,3\nb,0,1,2,3\na,1,1,2,3\n", "line 4: experiment a continues"),
    ("experiment,time_s,r_mm,y_mm,u_pwm\n,0,1,2,3\n", "line 2: experiment '' is not a name"),
])
def test_steps_csv_refuses_bad_files_in_one_line(tmp_path, text, message):
    f = tmp_path / "bad.csv"
    f.write_text(text)
    with pytest.raises(LogError, match=message) as exc:
        read_steps_csv(f)
    assert str(f) in str(exc.value) and "\n" not in str(exc.value)
    with pytest.raises(LogError, match="no such file"):
        read_steps_csv(tmp_path / "none.csv")
