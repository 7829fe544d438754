"""Hostile and careless input to every ``ngmpc`` command (issue 14).

Each case is one that made current main print a traceback, run out of memory, destroy files
or crash. The rule checked for each: exit code 2 (130 / 143 for a signal), exactly one line on
stderr that names the field, flag or file, no traceback, and nothing created or changed on
disk (a listing of the folders involved, with sizes, modes and contents, before and after).
Where a refusal must come before the work, the command functions are replaced by a sentinel
that fails the test if it is ever called.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ngmpc_cli import main as cli
from ngmpc_cli.main import main
from ngmpc_jax.config import load_config
from ngmpc_jax.io import MARKER, OutputDir, OutputError

from .conftest import PAPER, ROOT

PHYSICS = ROOT / "configs" / "physics.toml"
SMALL = ["--set", "experiment.duration_s=1", "--set", "experiment.distances_mm=[10.0]"]


# ----------------------------------------------------------------------------- helpers


def _lines(err: str) -> list[str]:
    """stderr's lines, a progress bar's carriage-return frames dropped."""
    out = []
    for line in err.splitlines():
        line = line.rsplit("\r", 1)[-1].strip()
        if line:
            out.append(line)
    return out


def snapshot(*folders: Path) -> dict:
    """Everything under ``folders`` (hidden names too, links not followed): type, mode, size, content."""
    snap = {}
    for folder in folders:
        folder = Path(folder)
        if not os.path.lexists(folder):
            snap[str(folder)] = None
            continue
        for dirpath, dirnames, filenames in os.walk(folder):
            for name in dirnames + filenames:
                p = Path(dirpath) / name
                st = os.lstat(p)
                body = None
                if stat.S_ISREG(st.st_mode):
                    body = hashlib.sha256(p.read_bytes()).hexdigest()
                elif stat.S_ISLNK(st.st_mode):
                    body = os.readlink(p)
                snap[str(p)] = (stat.S_IFMT(st.st_mode), stat.S_IMODE(st.st_mode), st.st_size, st.st_mtime_ns, body)
    return snap


def refused(rc: int, err: str, needle: str, code: int = 2) -> str:
    assert rc == code, err
    assert "Traceback" not in err, err
    lines = _lines(err)
    assert len(lines) == 1, err
    assert needle in lines[0], lines[0]
    return lines[0]


def run(capsys, *argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.fixture
def no_work(monkeypatch):
    """Replace every command by a sentinel: a refusal must come before the work starts."""
    called = []

    def sentinel(args, cfg):
        called.append(args.command)
        raise AssertionError(f"the work of {args.command} started")

    monkeypatch.setattr(cli, "_COMMANDS", {k: sentinel for k in cli._COMMANDS})
    return called


@pytest.fixture
def here(tmp_path, monkeypatch):
    """Run in an empty tmp_path (relative --out lands there)."""
    monkeypatch.chdir(tmp_path)
    return tmp_path


def _bad_utf8(folder: Path) -> Path:
    p = folder / "latin1.toml"
    p.write_bytes(PAPER.read_bytes().replace(b"# prediction horizon", b"# horizon de pr\xe9diction"))
    return p


# Every command that writes an output folder, with the small arguments that make it cheap.
OUT_COMMANDS = {
    "simulate": ["simulate", PAPER, *SMALL],
    "montecarlo": ["montecarlo", PAPER, "--n", "8", "--no-progress", *SMALL],
    "tune": ["tune", PAPER, "--no-progress", *SMALL, "--set", "tuning.steps=2"],
    "grid": ["grid", PAPER, "--no-progress", *SMALL],
    "export": ["export", PAPER],
    "reproduce-paper": ["reproduce-paper", PAPER, "--no-tune-baselines"],
    "identify": ["identify", PHYSICS, "--samples", "200", "--set", "tuning.duration_s=1", *SMALL],
}


# ----------------------------------------------------------------------------- 1. tracebacks


def test_non_utf8_config_file(capsys, here, no_work):
    bad = _bad_utf8(here)
    before = snapshot(here)
    line = refused(*run(capsys, "simulate", bad, "--out", here / "o")[::2], str(bad))
    assert "UTF-8" in line and "offset" in line
    assert snapshot(here) == before and no_work == []


def test_non_utf8_gains_file(capsys, here):
    bad = _bad_utf8(here)
    before = snapshot(here)
    # --gains is read by the command itself (the real one here), which must stop at the file
    rc, _, err = run(capsys, "montecarlo", PAPER, "--gains", bad, "--n", "8", "--out", here / "o", *SMALL)
    refused(rc, err, str(bad))
    assert snapshot(here) == before


@pytest.mark.parametrize("argv", [
    ["export", PAPER, "--montecarlo", "2", "--seed", "-1"],
    ["export", PAPER, "--seed", str(2**32)],       # export took seeds >= 2^32 that montecarlo refused
    ["identify", PHYSICS, "--seed", "-1"],
    ["identify", PHYSICS, "--seed", str(2**32)],
    ["montecarlo", PAPER, "--seed", "-1"],
    ["montecarlo", PAPER, "--seed", str(2**32)],
])
def test_seeds_range_checked(capsys, here, no_work, argv):
    refused(*run(capsys, *argv, "--out", here / "o")[::2], "--seed must be in [0, 2^32)")
    assert list(here.iterdir()) == [] and no_work == []


def test_seed_bounds_are_inclusive_exclusive():
    """The accepted range is exactly [0, 2^32): both ends, checked on the flag parser's own check."""
    ns = lambda seed: cli._build_parser().parse_args(["identify", str(PHYSICS), "--out", "x", "--seed", str(seed)])  # noqa: E731
    cli._check_flags(ns(0))
    cli._check_flags(ns(2**32 - 1))
    with pytest.raises(Exception, match="--seed"):
        cli._check_flags(ns(2**32))


def test_deeply_nested_toml(capsys, here, no_work):
    deep = here / "deep.toml"
    deep.write_text("[plant]\nAp = " + "[" * 100_000 + "]" * 100_000 + "\n")
    before = snapshot(here)
    refused(*run(capsys, "design", deep)[::2], str(deep))
    refused(*run(capsys, "design", PAPER, "--set", "mpc.R=" + "[" * 5000 + "]" * 5000)[::2], "mpc.R")
    assert snapshot(here) == before


def test_verify_refuses_what_is_not_a_gain_file(capsys, here):
    refused(*run(capsys, "verify", "/dev/zero")[::2], "not a regular file")   # read forever before
    refused(*run(capsys, "verify", here)[::2], "not a regular file")
    refused(*run(capsys, "verify", "")[::2], "empty")
    deep = here / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    refused(*run(capsys, "verify", deep)[::2], str(deep))


# ----------------------------------------------------------------------------- 2. unusable --out


BAD_OUTS = [
    ("/proc/ngmpc-hostile/out", "/proc"),               # no folder can be made there
    ("somefile/out", "somefile is not a folder"),       # a path inside a regular file (what unwritable looks like)
    ("somefile/deeper/out", "somefile is not a folder"),
    (".", "current folder"),
    ("..", "current folder"),
    ("x" * 256, "too long"),                            # over NAME_MAX
    ("nested/" + "y" * 300 + "/z", "too long"),         # left a stray 'nested' before
    ("", "empty"),                                      # was silently ignored by simulate
]


@pytest.mark.parametrize("out,needle", BAD_OUTS)
def test_unusable_out_refused_before_the_work(capsys, here, no_work, out, needle):
    (here / "somefile").write_text("user data\n")
    before = snapshot(here)
    line = refused(*run(capsys, "simulate", PAPER, *SMALL, "--out", out)[::2], needle)
    assert "--out" in line
    assert snapshot(here) == before and no_work == []


@pytest.mark.parametrize("command", sorted(OUT_COMMANDS))
@pytest.mark.parametrize("out,needle", [("somefile/out", "not a folder"), (".", "current folder"),
                                        ("z" * 300, "too long")])
def test_every_command_checks_out_first(capsys, here, no_work, command, out, needle):
    (here / "somefile").write_text("user data\n")
    before = snapshot(here)
    refused(*run(capsys, *OUT_COMMANDS[command], "--out", out)[::2], needle)
    assert snapshot(here) == before and no_work == []


# ----------------------------------------------------------------------------- 3. bounds


BOUNDS = [
    (["montecarlo", PAPER, "--n", "1000000000000"], "--n must be in [1, 10,000,000]"),
    (["montecarlo", PAPER, "--n", "300000000"], "--n"),
    (["montecarlo", PAPER, "--n", "0"], "--n"),
    (["export", PAPER, "--montecarlo", "300000000"], "--montecarlo"),
    (["identify", PHYSICS, "--samples", "300000000"], "--samples must be in [100, 1,000,000]"),
    (["simulate", PAPER, "--set", "mpc.Np=100000000"], "mpc.Np must be in [1, 1000]"),
    (["simulate", PAPER, "--set", "mpc.N=60", "--set", "mpc.Np=60", "--set", "mpc.n_constrained=60"], "mpc.N must"),
    (["simulate", PAPER, "--set", "mpc.Np=60", "--set", "mpc.n_constrained=60"], "mpc.n_constrained must be in [1, 50]"),
    (["simulate", PAPER, "--set", "perturbations.delay=2000"], "perturbations.delay must be <= 100"),
    (["simulate", PAPER, "--set", "perturbations.delay={dist='uniform', low=0, high=2000}"], "perturbations.delay.high"),
    (["simulate", PAPER, "--set", "perturbations.delay={dist='choice', values=[0, 2000]}"], "perturbations.delay.values"),
    # a delay longer than the experiment (1 s = 100 samples)
    (["simulate", PAPER, "--set", "experiment.duration_s=0.5", "--set", "perturbations.delay=60"],
     "perturbations.delay must be < the 50 samples"),
    (["tune", PAPER, "--set", "tuning.duration_s=1", "--set", "perturbations.delay=100"], "tuning.duration_s"),
    (["simulate", PAPER, "--set", "experiment.duration_s=40000"], "experiment.duration_s"),   # 3 x 4e6 samples kept
    (["montecarlo", PAPER, "--set", "experiment.duration_s=10000"], "montecarlo.envelope_scenarios"),
    (["simulate", PAPER, "--distance", "10"] + ["--distance", "20"] * 1000, "--distance"),
]


@pytest.mark.parametrize("argv,needle", BOUNDS)
def test_bounds_refused_before_the_work(capsys, here, no_work, argv, needle):
    refused(*run(capsys, *argv, "--out", here / "o")[::2], needle)
    assert list(here.iterdir()) == [] and no_work == []


def test_bounds_admit_their_limits():
    """Each bound admits its own limit (no off-by-one): the largest accepted values load."""
    cfg = load_config(PAPER, ["mpc.Np=1000", "mpc.N=20", "mpc.n_constrained=50", "perturbations.delay=100",
                              "mpc.u_min=-255", "mpc.u_max=255", "mpc.du_min=-510", "mpc.du_max=510"])
    assert (cfg.mpc.Np, cfg.mpc.N, cfg.mpc.n_constrained) == (1000, 20, 50)
    assert cfg.perturbations.get("delay").value == 100
    load_config(PAPER, ["experiment.duration_s=1.01", "perturbations.delay=100"])   # 101 samples > 100
    with pytest.raises(Exception, match="perturbations.delay must be < the 100 samples"):
        load_config(PAPER, ["experiment.duration_s=1", "perturbations.delay=100"])
    for bad, field in (("mpc.Np=1001", "mpc.Np"), ("mpc.N=21", "mpc.N"), ("perturbations.delay=101", "delay"),
                       ("mpc.du_max=510.5", "mpc.du_max")):
        with pytest.raises(Exception, match=field):
            load_config(PAPER, [bad, "mpc.n_constrained=1"])


# ----------------------------------------------------------------------------- 4. --out over what exists


def _earlier(folder: Path, command: str) -> None:
    folder.mkdir()
    (folder / "old.txt").write_text("earlier output\n")
    (folder / MARKER).write_text(json.dumps({"command": command, "created": "2024-01-01T00:00:00Z"}))


def test_foreign_folder_is_refused_untouched(capsys, here, no_work):
    user = here / "mine"
    user.mkdir()
    (user / "thesis.tex").write_text("two years of work\n")
    (user / "sub").mkdir()
    (user / "sub" / "data.csv").write_text("1,2\n")
    before = snapshot(here)
    for command in OUT_COMMANDS:
        line = refused(*run(capsys, *OUT_COMMANDS[command], "--out", user)[::2], "--overwrite")
        assert str(user) in line
    assert snapshot(here) == before and no_work == []


def test_earlier_output_of_another_command_is_refused(capsys, here, no_work):
    _earlier(here / "o", "tune")
    before = snapshot(here)
    refused(*run(capsys, "simulate", PAPER, *SMALL, "--out", here / "o")[::2], "`ngmpc tune` output")
    assert snapshot(here) == before


@pytest.mark.parametrize("overwrite", [[], ["--overwrite"]])
def test_file_and_symlink_are_never_replaced(capsys, here, no_work, overwrite):
    (here / "f").write_text("a file\n")
    (here / "target").mkdir()
    (here / "target" / "x").write_text("behind the link\n")
    (here / "link").symlink_to("target")
    (here / "dangling").symlink_to("nowhere")
    before = snapshot(here)
    refused(*run(capsys, "simulate", PAPER, *SMALL, "--out", "f", *overwrite)[::2], "not a folder")
    refused(*run(capsys, "simulate", PAPER, *SMALL, "--out", "link", *overwrite)[::2], "symbolic link")
    refused(*run(capsys, "simulate", PAPER, *SMALL, "--out", "dangling", *overwrite)[::2], "symbolic link")
    assert snapshot(here) == before   # no .NAME.old-PID either


def _listing(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_replace_rules_and_modes(capsys, here):
    """Empty folder, earlier output of the same command, --overwrite; a/../b; modes follow the umask."""
    old = os.umask(0o022)
    try:
        here.joinpath("empty").mkdir()
        rc, _, err = run(capsys, "simulate", PAPER, *SMALL, "--out", "empty")
        assert rc == 0 and err == "", err
        assert _listing(here / "empty") == [MARKER, "metrics.json", "step_responses.png", "trajectories.csv"]
        assert stat.S_IMODE(os.stat(here / "empty").st_mode) == 0o755
        for f in (here / "empty").iterdir():
            assert stat.S_IMODE(os.stat(f).st_mode) == 0o644, f
        assert json.loads((here / "empty" / MARKER).read_text())["command"] == "simulate"
        # run again: an earlier simulate output is replaced, and no .empty.old-* / .tmp-* is left
        first = (here / "empty" / "metrics.json").read_text()
        rc, _, err = run(capsys, "simulate", PAPER, *SMALL, "--out", "empty", "--set", "nonlinear_gain.k=0")
        assert rc == 0, err
        assert (here / "empty" / "metrics.json").read_text() != first   # CMPC now, NG-CMPC before
        assert _listing(here) == ["empty"]
        # a foreign folder with --overwrite
        (here / "mine").mkdir()
        (here / "mine" / "x.txt").write_text("x")
        rc, _, err = run(capsys, "simulate", PAPER, *SMALL, "--out", "mine", "--overwrite")
        assert rc == 0, err
        assert "x.txt" not in _listing(here / "mine") and _listing(here) == ["empty", "mine"]
        # a/../b is b: no stray a
        rc, _, err = run(capsys, "simulate", PAPER, *SMALL, "--out", "a/../b")
        assert rc == 0, err
        assert _listing(here) == ["b", "empty", "mine"]
        # missing parents are made (and would be removed on failure, see below)
        rc, _, err = run(capsys, "simulate", PAPER, *SMALL, "--out", "p/q/r")
        assert rc == 0 and (here / "p" / "q" / "r" / "metrics.json").exists()
        assert stat.S_IMODE(os.stat(here / "p").st_mode) == 0o755
    finally:
        os.umask(old)


def test_failure_after_reservation_leaves_nothing(capsys, here, monkeypatch):
    """A command that fails (ConfigError) or is interrupted after --out was reserved: no temp, no parents."""
    from ngmpc_jax.config import ConfigError

    def failing(args, cfg):
        from ngmpc_jax.io import atomic_dir

        with atomic_dir(args.out) as tmp:
            (tmp / "half.csv").write_text("half")
            raise ConfigError("mpc.R went wrong half-way")

    def interrupted(args, cfg):
        from ngmpc_jax.io import atomic_dir

        with atomic_dir(args.out) as tmp:
            (tmp / "half.csv").write_text("half")
            raise KeyboardInterrupt

    _earlier(here / "o", "simulate")
    before = snapshot(here)
    monkeypatch.setattr(cli, "_COMMANDS", {**cli._COMMANDS, "simulate": failing})
    refused(*run(capsys, "simulate", PAPER, *SMALL, "--out", "new/parents/o")[::2], "mpc.R")
    refused(*run(capsys, "simulate", PAPER, *SMALL, "--out", "o")[::2], "mpc.R")
    assert snapshot(here) == before
    monkeypatch.setattr(cli, "_COMMANDS", {**cli._COMMANDS, "simulate": interrupted})
    refused(*run(capsys, "simulate", PAPER, *SMALL, "--out", "new/parents/o")[::2], "interrupted", 130)
    assert snapshot(here) == before


def test_disk_full_while_writing(capsys, here, monkeypatch):
    """ENOSPC in the write phase (after the work): one line naming --out, nothing left, the earlier output kept."""
    _earlier(here / "o", "simulate")
    before = snapshot(here)
    real = Path.write_text

    def full(self, *a, **kw):
        if self.name == "trajectories.csv":
            raise OSError(28, "No space left on device", str(self))
        return real(self, *a, **kw)

    monkeypatch.setattr(Path, "write_text", full)
    line = refused(*run(capsys, "simulate", PAPER, *SMALL, "--out", "o")[::2], "No space left on device")
    assert line.startswith("ngmpc simulate: error: --out o: cannot write the output")
    assert snapshot(here) == before


def test_replacement_falls_back_and_restores(here, monkeypatch):
    """Without renameat2's exchange the old output is renamed aside and deleted; if the second rename
    fails, the old output is put back and nothing is left."""
    import ngmpc_jax.io as nio

    monkeypatch.setattr(nio, "_exchange", lambda a, b: False)
    _earlier(here / "o", "simulate")
    od = OutputDir(here / "o", command="simulate")
    (od.tmp / "new.txt").write_text("new")
    od.commit()
    assert _listing(here / "o") == [MARKER, "new.txt"] and _listing(here) == ["o"]

    before = snapshot(here)
    od = OutputDir(here / "o", command="simulate")
    (od.tmp / "newer.txt").write_text("newer")
    real, calls = os.rename, []

    def flaky(a, b):
        calls.append((a, b))
        if len(calls) == 3:   # rename(tmp, out) after rename(out, old)
            raise OSError(28, "No space left on device")
        return real(a, b)

    monkeypatch.setattr(nio.os, "rename", flaky)
    with pytest.raises(OutputError, match="No space left"):
        od.commit()
    monkeypatch.setattr(nio.os, "rename", real)
    od.discard()
    assert snapshot(here) == before


# ----------------------------------------------------------------------------- 6. minor


@pytest.mark.parametrize("item", ["mpc.R=0.1\nNp=1", "mpc.R=0.1\rNp=1", "mpc.R=0.1\n"])
def test_set_value_must_be_one_line(capsys, no_work, item):
    refused(*run(capsys, "design", PAPER, "--set", item)[::2], "--set 'mpc.R=0.1")


@pytest.mark.parametrize("item", ["perturbations.gain.dist=[1]", "perturbations.gain.dist={x=1}",
                                  "perturbations.gain={dist=[1]}"])
def test_a_distribution_kind_that_is_not_a_word(capsys, no_work, item):
    """A list or table as a family's dist was a TypeError traceback (unhashable), not one line."""
    refused(*run(capsys, "design", PAPER, "--set", item)[::2], "perturbations.gain.dist must be one of fixed")


def test_overflowing_plant_one_line_no_warnings():
    p = subprocess.run([sys.executable, "-m", "ngmpc_cli", "design", str(PAPER), "--set", "plant.Cp=[1e308, 0, 0]"],
                       capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 2 and "Traceback" not in p.stderr and "Warning" not in p.stderr, p.stderr
    assert p.stderr.strip() == ("ngmpc design: error: plant.Cp[0] must be in [-1e6, 1e6] (larger entries overflow "
                                "the model's rank tests), got 1e+308")


@pytest.mark.parametrize("override,field", [("mpc.u_max=1e308", "mpc.u_max"), ("mpc.u_max=256", "mpc.u_max"),
                                            ("mpc.u_min=-255.5", "mpc.u_min"), ("plant.Ap=[[1e7, 0, 0], [0, 1, 0], [0, 0, 1]]", "plant.Ap[0][0]")])
def test_pwm_and_plant_ranges(capsys, no_work, override, field):
    line = refused(*run(capsys, "design", PAPER, "--set", override)[::2], field)
    if "u_m" in field:
        assert "8-bit" in line


def test_unstable_plant_warns_once(capsys):
    """A model identified on the physics plant (the one physics.toml carried before its calibration to
    Table 2) has a pole just outside the unit circle: accepted, one warning line with the pole's modulus
    (computed here with NumPy), after the command's output."""
    marginal = "[[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.6391892143574305, -2.1060526196689167, 2.4669014694960443]]"
    cfg = load_config(PHYSICS, [f"plant.Ap={marginal}"])
    rho = np.max(np.abs(np.linalg.eigvals(np.asarray(cfg.plant.Ap))))
    assert rho >= 1.0
    rc, out, err = run(capsys, "simulate", PHYSICS, "--controller", "cmpc", *SMALL, "--set", "tuning.duration_s=1",
                       "--set", f"plant.Ap={marginal}")
    assert rc == 0 and "CMPC on" in out
    assert _lines(err) == [f"ngmpc simulate: warning: plant.Ap has a pole with |p| = {rho:.6g} >= 1: the open-loop "
                           "plant is not stable (an integrating plant's identified model can be marginal; check "
                           "plant.Ap)"]
    rc, _, err = run(capsys, "simulate", PAPER, "--controller", "cmpc", *SMALL)   # poles 0.9992, 0.6811, 0.1887
    assert rc == 0 and err == ""
    # a config error wins: one line, no warning
    rc, _, err = run(capsys, "simulate", PHYSICS, "--set", "mpc.R=-1")
    refused(rc, err, "mpc.R")


# ----------------------------------------------------------------------------- 5. signals (real processes)


# SIGINT back to its default first: a process started with SIGINT ignored (pytest run as a shell's
# background job) keeps it ignored, as it should, and would not be interrupted.
_DFL = ("import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_DFL); "
        "os.execv(sys.executable, [sys.executable, '-m', 'ngmpc_cli', *sys.argv[1:]])")


def _spawn(argv):
    return subprocess.Popen([sys.executable, "-c", _DFL, *map(str, argv)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT)


def _wait_for(cond, timeout=120.0, poll=0.01):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if cond():
            return True
        time.sleep(poll)
    return False


def _temps(parent: Path) -> list[Path]:
    return [p for p in parent.iterdir() if ".tmp-" in p.name or ".old-" in p.name]


def _interrupt(tmp_path, argv, sig, *, after=1.0, in_write_phase=False):
    parent = tmp_path / "runs"
    parent.mkdir(exist_ok=True)
    before = snapshot(parent)
    proc = _spawn([*argv, "--out", parent / "out"])
    try:
        # the temporary folder appears once the config and --out are checked: the work has started
        assert _wait_for(lambda: bool(_temps(parent)) or proc.poll() is not None), "the command never started"
        if in_write_phase:  # a file written into the temporary folder: the write phase
            _wait_for(lambda: proc.poll() is not None or any(any(t.iterdir()) for t in _temps(parent)), poll=0.002)
        else:
            time.sleep(after)
        if proc.poll() is not None:
            return None  # finished before the signal could be sent
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    name = signal.Signals(sig).name
    assert proc.returncode == {signal.SIGINT: 130, signal.SIGTERM: 143}[sig], (proc.returncode, err)
    line = refused(proc.returncode, err, f"interrupted ({name})", proc.returncode)
    assert snapshot(parent) == before, sorted(os.listdir(parent))
    return line


MC = ["montecarlo", PAPER, "--n", "100000", "--no-progress"]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_during_montecarlo(tmp_path, sig):
    line = _interrupt(tmp_path, MC, sig, after=3.0)   # JAX imported and compiling or running by then
    assert line == f"ngmpc montecarlo: interrupted ({signal.Signals(sig).name})"


@pytest.mark.slow
def test_sigint_during_tune_never_segfaults(tmp_path):
    """Ctrl-C during `ngmpc tune configs/paper.toml` crashed with SIGSEGV in 5 of 6 runs."""
    for i in range(6):
        assert _interrupt(tmp_path, ["tune", PAPER, "--no-progress"], signal.SIGINT, after=2.0 + i) is not None


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_during_the_write_phase(tmp_path, sig):
    """Signalled while the files are being written: no .NAME.tmp-* is left, --out is not created."""
    argv = ["montecarlo", PAPER, "--n", "64", "--no-progress", "--set", "experiment.duration_s=2"]
    for _ in range(3):
        if _interrupt(tmp_path, argv, sig, in_write_phase=True) is not None:
            return
    pytest.fail("the command finished every time before the signal")


@pytest.mark.slow
def test_signal_while_replacing_an_earlier_output(tmp_path):
    """Replacing an earlier output, interrupted: the old output survives whole (or the new one is
    complete), and no .NAME.old-* or .NAME.tmp-* is left."""
    parent = tmp_path / "runs"
    parent.mkdir()
    argv = ["montecarlo", PAPER, "--n", "16", "--no-progress", "--set", "experiment.duration_s=2", "--out",
            parent / "out"]
    first = _spawn(argv)
    _, err = first.communicate(timeout=300)
    assert first.returncode == 0, err
    old = snapshot(parent)
    proc = _spawn(argv)
    assert _wait_for(lambda: proc.poll() is not None or any(any(t.iterdir()) for t in _temps(parent)), poll=0.002)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode in (0, 143), err
    assert _temps(parent) == [] and _listing(parent) == ["out"]
    # whichever output is there is whole: the old one (signalled before the rename) or the new one
    assert {"summary.json", "scenarios.csv", "histograms.png", "envelope.png", "failures.png",
            MARKER} <= set(_listing(parent / "out"))
    assert json.loads((parent / "out" / "summary.json").read_text())["n_scenarios"] == 16
    assert len((parent / "out" / "scenarios.csv").read_text().splitlines()) == 17
    if proc.returncode == 143 and snapshot(parent) != old:
        assert "interrupted (SIGTERM)" in err   # it was signalled during the rename: the new output is complete


@pytest.mark.slow
def test_inherited_ignored_sigint_stays_ignored(tmp_path):
    """Started with SIGINT ignored (nohup, a shell's background job): Ctrl-C does not stop it, SIGTERM does."""
    parent = tmp_path / "runs"
    parent.mkdir()
    ign = _DFL.replace("signal.SIG_DFL", "signal.SIG_IGN")
    proc = subprocess.Popen([sys.executable, "-c", ign, *map(str, MC), "--out", str(parent / "out")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert _wait_for(lambda: bool(_temps(parent)) or proc.poll() is not None)
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        time.sleep(1.0)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    refused(proc.returncode, err, "ngmpc montecarlo: interrupted (SIGTERM)", 143)
    assert list(parent.iterdir()) == []
