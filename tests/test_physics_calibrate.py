"""ngmpc calibrate: the measured table's checks, the final-value step metrics against closed forms,
and the command's bad-input behaviour (one line, exit 2, nothing written)."""

import math
from pathlib import Path

import numpy as np
import pytest

from ngmpc_jax.config import ConfigError, load_config
from tuning import calibration_io as cio
from tuning import physics_calibrate as pc

ROOT = Path(__file__).resolve().parents[1]
PHYSICS, PAPER = str(ROOT / "configs" / "physics.toml"), str(ROOT / "configs" / "paper.toml")


def test_packaged_table_is_the_papers():
    """The default measured table (the packaged copy) holds Table 2's 47 numbers (PI's 150 mm OS is 'max')."""
    m = cio.load_measured(cio.default_measured())
    assert sorted(m) == ["cmpc", "ng-cmpc", "pfc-o", "pi"]
    assert m["cmpc"][50.0] == {"t_r_s": 0.775, "t_s_s": 1.528, "overshoot_pct": 1.0, "e_ss_mm": 0.0}
    assert m["pfc-o"][150.0]["e_ss_mm"] == 2.12 and m["pi"][100.0]["overshoot_pct"] == 38.467
    assert m["pi"][150.0]["overshoot_pct"] is None
    assert sum(v is not None for c in m.values() for d in c.values() for v in d.values()) == 47


@pytest.mark.parametrize("text, field", [
    ("distance_mm,controller,t_r_s,t_s_s,overshoot_pct\n50,CMPC,1,1,1\n", "e_ss_mm"),
    ("distance_mm,controller,t_r_s,t_s_s,overshoot_pct,e_ss_mm\n50,LQR,1,1,1,0\n", "controller"),
    ("distance_mm,controller,t_r_s,t_s_s,overshoot_pct,e_ss_mm\n50,CMPC,fast,1,1,0\n", "t_r_s"),
    ("distance_mm,controller,t_r_s,t_s_s,overshoot_pct,e_ss_mm\n-5,CMPC,1,1,1,0\n", "distance_mm"),
    ("distance_mm,controller,t_r_s,t_s_s,overshoot_pct,e_ss_mm\n50,PI,1,1,1,0\n", "CMPC"),
    ("", "no rows"),
])
def test_bad_measured_table_names_the_field(tmp_path, text, field):
    f = tmp_path / "m.csv"
    f.write_text(text)
    with pytest.raises(ConfigError) as e:
        cio.load_measured(f)
    msg = str(e.value)
    assert "\n" not in msg and str(f) in msg and field in msg


def test_final_value_metrics_of_a_first_order_response():
    """y = f (1 - exp(-t / tau)): t_r = tau ln 9, t_s = tau ln 50 (2 % band), no overshoot, by hand."""
    cfg = load_config(PHYSICS)
    Ts, tau, f = cfg.plant.Ts, 0.3, 45.0
    t = np.arange(2000) * Ts
    y = f * (1.0 - np.exp(-t / tau))
    m = pc.final_value_metrics(y[None, :], [0.0], cfg, refs=[50.0])
    assert abs(m.rise_time_s[0] - tau * math.log(9.0)) < 2e-3        # interpolated crossings
    assert abs(m.settling_time_s[0] - tau * math.log(50.0)) <= Ts    # first sample inside the band
    assert m.overshoot_pct[0] == 0.0 and abs(m.steady_state_error_mm[0] - 5.0) < 1e-9


def test_velocity_gain_of_eq1():
    """eq. (1): 0.0016 / ((1 - 0.6811) (1 - 0.1887)), the poles the paper gives."""
    Ap = [[0, 1, 0], [0, 0, 1], [0.1284, -0.9976, 1.8690]]
    assert abs(pc.velocity_gain(Ap, [0.0016, 0, 0]) / (0.0016 / ((1 - 0.6811) * (1 - 0.1887))) - 1) < 2e-3


def test_calibrate_bad_input_exits_2_and_writes_nothing(tmp_path, capsys):
    from ngmpc_cli.main import main

    bad = tmp_path / "bad.csv"
    bad.write_text("distance_mm,controller,t_r_s\n50,CMPC,1\n")
    out = tmp_path / "out"
    assert main(["calibrate", PHYSICS, "--measured", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "t_s_s" in err[0] and str(bad) in err[0]
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["bad.csv"]
    assert main(["calibrate", PHYSICS, "--measured", str(tmp_path / "none.csv"), "--out",
                 str(out)]) == 2
    assert "none.csv" in capsys.readouterr().err and not out.exists()
    assert main(["calibrate", PAPER, "--out", str(out)]) == 2  # an ARX config: nothing to calibrate
    assert "plant.kind" in capsys.readouterr().err and not out.exists()


@pytest.mark.slow  # 20-32 s: in the slow pass, to keep the default suite under 15 minutes
def test_calibrate_writes_a_loadable_config_and_every_cell(tmp_path, capsys):
    """A minimal search (the config's own plant and one random candidate, no refinement): the outputs,
    a calibrated.toml that loads with the fitted values, and a calibration.md row for each measured cell."""
    from ngmpc_cli.main import main

    out = tmp_path / "cal"
    assert main(["calibrate", PHYSICS, "--n", "1", "--rounds", "0", "--no-progress", "--out", str(out)]) == 0
    assert "cells meet their target" in capsys.readouterr().out
    cfg = load_config(str(out / "calibrated.toml"))
    assert cfg.plant.kind == "physics"
    md = (out / "calibration.md").read_text()
    rows = [ln for ln in md.splitlines() if ln.startswith("| ") and " | t_" in ln or " | e_ss_mm |" in ln
            or " | overshoot_pct |" in ln]
    assert len(rows) == 48  # 4 controllers x 3 distances x 4 metrics (PI's 150 mm overshoot unmeasured)
    assert "Identified model of the calibrated plant" in md


def test_search_never_picks_a_non_finite_score():
    """A candidate scored nan (e.g. a plant that never moves: its identification fit is 0/0) loses."""
    space = (("a", 0.0, 1.0, False),)
    score = lambda cs: np.asarray([np.nan if c["a"] < 0.5 else c["a"] for c in cs])  # noqa: E731
    best, s, n = pc.local_search(score, space, [{"a": 0.1}], np.random.default_rng(0), n_random=20, rounds=2,
                            per_round=8, elite=2, spread=0.2, log=lambda m: None)
    assert best["a"] >= 0.5 and s == best["a"] and math.isfinite(s) and n == 37
