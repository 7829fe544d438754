"""The ``ngmpc`` command: outputs, and one-line errors with exit code 2 for every bad input."""

import json
import subprocess
import sys

import numpy as np
import pytest

from ngmpc_cli.main import main

from .conftest import PAPER


def run(capsys, *argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def test_design_json_keys_and_values(capsys):
    rc, out, err = run(capsys, "design", PAPER, "--json")
    assert rc == 0, err
    d = json.loads(out)
    for key in ["A", "B", "C", "eigenvalues", "Al", "L0", "Omega", "Psi", "K_mpc", "K_obs",
                "k_nl_at_e_max", "knl_stability_bound", "closed_loop_spectral_radius"]:
        assert key in d
    np.testing.assert_allclose(d["eigenvalues"], [0.1887, 0.6811, 0.9992, 1.0], atol=5e-5)
    assert d["eigenvalues"] == sorted(d["eigenvalues"])
    assert d["k_nl_at_e_max"] == pytest.approx(1.811, abs=5e-4)
    assert 0 < d["closed_loop_spectral_radius"] < 1
    # The bound is where the spectral radius of the closed loop crosses 1 (checked
    # with an independent eigenvalue scan below and above it).
    assert d["knl_stability_bound"] > d["k_nl_at_e_max"]
    np.testing.assert_allclose(np.array(d["A"])[3], [0, 0.0016, 0, 1])


def test_knl_bound_brackets_the_loss_of_stability(paper_design):
    from ngmpc_jax.stability import closed_loop_matrix, knl_stability_bound
    plant, _, _, d = paper_design
    g = knl_stability_bound(plant, d, tol=1e-4)
    rho = lambda x: np.max(np.abs(np.linalg.eigvals(np.asarray(closed_loop_matrix(plant, d, x)))))  # noqa: E731
    assert rho(g - 1e-3) < 1.0 <= rho(g + 1e-3)
    # separation principle: eig(Acl) = eig(A - B K_g) U eig(A - K_obs C)
    A, B, C = (np.asarray(x) for x in (d.A, d.B, d.C))
    K = np.asarray(d.K_mpc).copy()
    K[-1] *= 1.5
    # compared as characteristic polynomials: the paper's clustered observer poles make the
    # individual eigenvalues ill-conditioned; 2n+2 = 8 closed-loop modes = 2 (n+1) factor modes
    want = np.polymul(np.poly(A - B @ K[None, :]), np.poly(A - np.outer(np.asarray(d.K_obs), C[0])))
    got = np.poly(np.asarray(closed_loop_matrix(plant, d, 1.5)))
    np.testing.assert_allclose(got, want, atol=1e-9)


def test_design_readable_summary(capsys):
    rc, out, _ = run(capsys, "design", PAPER)
    assert rc == 0 and "K_mpc" in out and "stability bound" in out


def test_simulate_json_with_trajectory(capsys):
    rc, out, err = run(capsys, "simulate", PAPER, "--json", "--trajectory", "--distance", "80", "--controller", "cmpc")
    assert rc == 0, err
    d = json.loads(out)
    assert d["controller"] == "cmpc"
    (row,) = d["results"]
    assert set(row) == {"distance_mm", "start_mm", "reference_mm", "rise_time_s", "settling_time_s", "overshoot_pct",
                        "steady_state_error_mm", "max_abs_u_pwm", "peak_to_peak_mm", "y_mm", "u_pwm"}
    assert len(row["y_mm"]) == len(row["u_pwm"]) == 2000
    assert row["distance_mm"] == 80.0 and row["max_abs_u_pwm"] <= 255.0
    assert row["start_mm"] == 0.0 and row["reference_mm"] == 80.0
    assert d["gains"]["kind"] == "config" and d["gains"]["file"] == str(PAPER)


def test_simulate_json_without_trajectory_and_set_override(capsys):
    rc, out, _ = run(capsys, "simulate", PAPER, "--json", "--set", "experiment.duration_s=3",
                     "--set", "experiment.distances_mm=[40.0, 60.0]")
    assert rc == 0
    d = json.loads(out)
    assert [r["distance_mm"] for r in d["results"]] == [40.0, 60.0]
    assert "y_mm" not in d["results"][0]


def test_simulate_out_folder(capsys, tmp_path):
    out = tmp_path / "paper"
    rc, stdout, err = run(capsys, "simulate", PAPER, "--out", out)
    assert rc == 0, err
    assert sorted(p.name for p in out.iterdir()) == [".ngmpc-output.json", "metrics.json", "step_responses.png",
                                                     "trajectories.csv"]
    assert json.loads((out / ".ngmpc-output.json").read_text())["command"] == "simulate"
    m = json.loads((out / "metrics.json").read_text())
    assert [r["distance_mm"] for r in m["results"]] == [50.0, 100.0, 150.0]
    lines = (out / "trajectories.csv").read_text().splitlines()
    assert lines[0] == "distance_mm,k,time_s,r_mm,y_mm,u_pwm" and len(lines) == 1 + 3 * 2000
    assert (out / "step_responses.png").read_bytes()[:4] == b"\x89PNG"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp folders left


BAD_SETS = [
    ("mpc.R=0", "mpc.R"),
    ("mpc.R=-1", "mpc.R"),
    ("mpc.alpha=1.0", "mpc.alpha"),
    ("mpc.alpha=-0.1", "mpc.alpha"),
    ("mpc.N=0", "mpc.N"),
    ("mpc.Np=2", "mpc.Np"),
    ("mpc.u_min=255.0", "mpc.u_min"),
    ("mpc.n_constrained=0", "mpc.n_constrained"),
    ("observer.poles=[0.1, 0.2, 0.3, 1.0]", "observer.poles[3]"),
    ("observer.poles=[0.1, 0.2, 0.3]", "observer.poles"),
    ("nonlinear_gain.e_max=0", "nonlinear_gain.e_max"),
    ("nonlinear_gain.k=-1", "nonlinear_gain.k"),
    ("mpc.alpha=nan", "mpc.alpha"),
    ("plant.Ap=[[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.1284, nan, 1.869]]", "plant.Ap[2][1]"),
    ("plant.Ts=0", "plant.Ts"),
    ("plant.Ts=-0.01", "plant.Ts"),
    ("plant.Bp=[0.0, 1.0]", "plant.Bp"),
    ("plant.Ap=[[0.0, 1.0], [0.0, 0.0, 1.0]]", "plant.Ap"),
    ("plant.Cp=[0.0, 0.0, 1.0, 0.0]", "plant.Cp"),
    ("plant.Ap=[[0.5, 0.0, 0.0], [0.0, 0.6, 0.0], [0.0, 0.0, 0.7]]", "plant"),  # unobservable from Cp
    ("experiment.distances_mm=[]", "experiment.distances_mm"),
    ("experiment.distances_mm=[50.0, 250.0]", "experiment.distances_mm[1]"),
    ("experiment.distances_mm=[0.0]", "experiment.distances_mm[0]"),
    ("experiment.duration_s=0", "experiment.duration_s"),
    ("mpc.foo=1", "mpc.foo"),
    ("extra.key=1", "extra"),
    ("mpc.R='abc'", "mpc.R"),
    ("mpc.Np=2.5", "mpc.Np"),
    ("mpc.R=true", "mpc.R"),
]


@pytest.mark.parametrize("override,field", BAD_SETS)
def test_bad_input_is_one_line_exit_2_no_output(capsys, tmp_path, override, field):
    out = tmp_path / "out"
    rc, stdout, err = run(capsys, "simulate", PAPER, "--set", override, "--out", out)
    assert rc == 2
    assert stdout == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert field in lines[0], lines[0]
    assert "Traceback" not in err
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_bad_distance_flag(capsys):
    rc, _, err = run(capsys, "simulate", PAPER, "--distance", "300")
    assert rc == 2 and "--distance" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("text,needle", [
    ("[plant\nAp = 1", "TOML syntax error"),
    ("", "[plant]"),
    ("[plant]\nAp = [[1.0]]\nBp = [1.0]\nCp = [1.0]\n", "mpc"),
])
def test_bad_files(capsys, tmp_path, text, needle):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    rc, _, err = run(capsys, "design", p)
    assert rc == 2 and needle in err and str(p) in err or needle in err
    assert len(err.strip().splitlines()) == 1


def test_missing_file(capsys, tmp_path):
    rc, _, err = run(capsys, "design", tmp_path / "nope.toml")
    assert rc == 2 and "nope.toml" in err and "no such" in err


def test_console_script_exit_code_and_no_traceback(tmp_path):
    p = subprocess.run([sys.executable, "-m", "ngmpc_cli", "simulate", str(PAPER), "--set", "mpc.R=-1"],
                       capture_output=True, text=True)
    assert p.returncode == 2
    assert p.stderr.strip() == "ngmpc simulate: error: mpc.R must be > 0, got -1"


@pytest.mark.parametrize("override,field", [
    ("mpc.n_constrained=21", "mpc.n_constrained"),
    ("mpc.du_min=5.0", "mpc.du_min"),       # rate window excludes 0: infeasible from u_max
    ("mpc.du_max=-5.0", "mpc.du_max"),
])
def test_bad_qp_settings(capsys, override, field):
    rc, _, err = run(capsys, "simulate", PAPER, "--set", override)
    assert rc == 2 and field in err and len(err.strip().splitlines()) == 1


def test_bad_rate_window_order(capsys):
    rc, _, err = run(capsys, "simulate", PAPER, "--set", "mpc.du_min=-1.0", "--set", "mpc.du_max=-2.0")
    assert rc == 2 and "mpc.du_m" in err and len(err.strip().splitlines()) == 1


def test_simulate_engine_realtime_same_json_shape(capsys):
    rc, out, err = run(capsys, "simulate", PAPER, "--json", "--engine", "realtime", "--distance", "60",
                       "--set", "mpc.n_constrained=3", "--set", "experiment.duration_s=4")
    assert rc == 0, err
    d = json.loads(out)
    rc2, out2, _ = run(capsys, "simulate", PAPER, "--json", "--distance", "60",
                       "--set", "mpc.n_constrained=3", "--set", "experiment.duration_s=4")
    d2 = json.loads(out2)
    assert set(d["results"][0]) == set(d2["results"][0])
    assert d["results"][0]["settling_time_s"] == pytest.approx(d2["results"][0]["settling_time_s"], abs=1e-9)


def test_simulate_engine_realtime_runs_the_gains_given(capsys, tmp_path):
    """--engine realtime --gains FILE runs FILE's gains (it ran the config's and recorded FILE): its metrics equal
    the jax engine's with the same gains, and differ from the config's own."""
    gains = tmp_path / "g.toml"
    gains.write_text(PAPER.read_text().replace("R = 0.1 ", "R = 2.0 ").replace("k = 12.0", "k = 3.0"))
    common = ["--json", "--distance", "60", "--set", "experiment.duration_s=4"]
    rows = {}
    for name, extra in (("rt", ["--engine", "realtime", "--gains", str(gains)]), ("jax", ["--gains", str(gains)]),
                        ("own", ["--engine", "realtime"])):
        rc, out, err = run(capsys, "simulate", PAPER, *common, *extra)
        assert rc == 0, err
        rows[name] = json.loads(out)["results"][0]
    assert rows["rt"]["rise_time_s"] == pytest.approx(rows["jax"]["rise_time_s"], abs=1e-9)
    assert rows["rt"]["settling_time_s"] == pytest.approx(rows["jax"]["settling_time_s"], abs=1e-9)
    assert rows["rt"]["rise_time_s"] != pytest.approx(rows["own"]["rise_time_s"], abs=1e-3)


@pytest.mark.parametrize("flags, expected", [("", None), ("--xla_force_host_platform_device_count=1", 1)])
def test_the_cli_runs_one_host_device_per_core(flags, expected):
    """Sharded work (Monte Carlo, a population's generation) uses every core only if the CLI asks
    XLA for one host device per core before JAX is imported; an explicit XLA_FLAGS count wins.
    (From 377f3a3 the request came after the parser had imported JAX, and did nothing.)"""
    import os
    from pathlib import Path

    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    if flags:
        env["XLA_FLAGS"] = flags
    code = "import ngmpc_cli.main, jax, os; print(len(jax.devices()), os.cpu_count())"
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                       cwd=Path(__file__).resolve().parents[1], timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    n, cores = map(int, p.stdout.split())
    assert n == (cores if expected is None else expected)
