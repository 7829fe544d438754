"""``tuning.batches``: several searches, each on its own batch, and a validation Monte Carlo that keeps one.

Checked against known answers: gains whose nonlinear gain is far past its stability bound fail on
every validation plant and are never kept, whatever their order; the kept search is the same search
a single-batch tune with that seed runs (the same gains to the last bit); the seeds' rules.
"""

import json
import types

import numpy as np
import pytest

import ngmpc_jax as ng
from ngmpc_jax.config import ConfigError, replace
from tuning.tune import _Search, choose_batch, tune, validation_config

from .conftest import PAPER

SMALL = ["experiment.duration_s=1.5", "tuning.generations=2", "tuning.population=8", "tuning.n_plants=1",
         "tuning.population_restarts=0", "tuning.validation_n=8", "tuning.holdout_n=4",
         "montecarlo.envelope_scenarios=0"]


def _fake(seed, params, loss=1.0):
    res = types.SimpleNamespace(loss=loss)
    return _Search(seed, None, res, None, False, params, 0.0)


def test_choose_batch_never_keeps_gains_that_fail_everywhere():
    cfg = ng.load_config(PAPER, ["experiment.duration_s=3.0", "tuning.validation_n=16", "tuning.batches=2"])
    good = ng.params_from_config(cfg)
    # k_nl(e_max) = cosh(40 * 1) ~ 1e17, past the paper's Jury bound (2.96) by 17 orders: unstable on every plant
    bad = good._replace(k=np.float64(40.0), e_max=np.float64(1.0))
    for order in ((good, bad), (bad, good)):
        searches = [_fake(1, order[0], 0.5), _fake(2, order[1], 0.1)]
        k, rows, kept = choose_batch(cfg, iter(searches))   # any iterable, as tune() passes a generator
        i_bad = order.index(bad)
        assert rows[i_bad]["validation_failure_rate"] == 1.0
        assert rows[1 - i_bad]["validation_failure_rate"] < 1.0
        assert k == 1 - i_bad and [r["kept"] for r in rows] == [i == k for i in range(2)] and kept is searches[k]
        assert [r["seed"] for r in rows] == [1, 2]


def test_the_validation_runs_the_batch_friction():
    cfg = ng.load_config(PAPER.parent / "physics.toml")
    assert cfg.tuning.batch_friction == "exact" and cfg.physics_plant.friction == "lugre"
    v = validation_config(cfg)
    assert v.physics_plant.friction == "exact" and v.montecarlo.envelope_scenarios == 0
    assert validation_config(ng.load_config(PAPER)).plant == ng.load_config(PAPER).plant


def test_the_kept_search_is_the_single_batch_tune_of_its_seed(monkeypatch):
    """The search the validation prefers is the one whose gains, objective and report come out, and it is
    the one-batch tune of its seed bit for bit. The validation's failure rate is made to prefer the second
    search (at this size every search fails on every validation plant: a tie keeps the first)."""
    import tuning.tune as T
    from tuning.report import report_md, summary_line, tune_summary

    real = T.validate

    def prefer_seed_2(cfg, search, **kw):
        row = real(cfg, search, **kw)
        return {**row, "validation_failure_rate": 0.0 if search.seed == 2 else 1.0}

    monkeypatch.setattr(T, "validate", prefer_seed_2)
    cfg = ng.load_config(PAPER, SMALL + ["tuning.batches=2"])
    out = tune(cfg, progress=False, evaluate_holdout=False)
    assert [r["seed"] for r in out.batches] == [1, 2] and [r["kept"] for r in out.batches] == [False, True]
    monkeypatch.setattr(T, "validate", real)
    one = tune(replace(cfg, {"tuning.batches": 1, "tuning.seed": 2}), progress=False, evaluate_holdout=False)
    assert one.batches is None
    for name in ("k", "e_max", "R", "alpha", "poles"):
        np.testing.assert_array_equal(getattr(out.tuned, name), getattr(one.tuned, name), err_msg=name)
    assert out.objective_tuned["loss"] == one.objective_tuned["loss"] == out.batches[1]["objective"]
    assert out.timing["batches"] == 2 and out.timing["validation_s"] > 0
    # generations fixed, no restarts: every search evaluates as many candidates as the kept one
    assert out.timing["evaluations"] == one.timing["evaluations"] == 2 * 8
    assert out.timing["evaluations_all_searches"] == 2 * out.timing["evaluations"]
    # the report, the summary line, summary.json (no NaN or infinity allowed) and tuned.toml's header
    md = report_md(out, "paper.toml")
    assert "## Searches" in md and md.count("| **yes** |") == 1 and "| 2 | " in md
    assert "best of 2 batches on 8 validation plants: seed 2" in summary_line(out, "x")
    d = json.loads(json.dumps(tune_summary(out), allow_nan=False))
    assert [r["seed"] for r in d["batches"]] == [1, 2]
    from tuning.report import tuned_toml

    assert "# Kept: the search on the batch of tuning.seed = 2, of tuning.batches = 2" in tuned_toml(out, "p", "v")


def test_searches_without_certified_gains_come_last():
    from tuning.tune import batch_key

    row = lambda fb, fr, ts: {"fell_back": fb, "validation_failure_rate": fr, "validation_settling_p95_s": ts}  # noqa
    assert sorted([row(True, 0.0, 1.0), row(False, 0.5, None), row(False, 0.5, 2.0)], key=batch_key) == [
        row(False, 0.5, 2.0), row(False, 0.5, None), row(True, 0.0, 1.0)]


@pytest.mark.slow
def test_searches_without_certified_gains_write_valid_json():
    """A margin no gains meet: every search falls back to the start; the outcome still writes (its
    objective was inf, which summary.json's strict JSON refused). 17 s of the default suite: slow pass."""
    from tuning.report import report_md, tune_summary

    cfg = ng.load_config(PAPER, SMALL + ["tuning.batches=2", "tuning.spectral_radius_margin=0.5"])
    out = tune(cfg, progress=False, evaluate_holdout=False)
    assert out.fell_back and all(r["fell_back"] and r["objective"] is None for r in out.batches)
    json.dumps(tune_summary(out), allow_nan=False)
    assert "none certified: the start's gains" in report_md(out, "paper.toml")


@pytest.mark.parametrize("sets, message", [
    (["tuning.batches=3", "tuning.holdout_seed=3"],
     "tuning.holdout_seed = 3 is the seed of one of the tuning.batches = 3 batches"),
    (["tuning.batches=2", "tuning.validation_seed=2"],
     "tuning.validation_seed = 2 is the seed of one of the tuning.batches = 2 batches"),
    (["tuning.batches=2", "tuning.validation_seed=1000"], "tuning.validation_seed = 1000 is the seed of the held-out"),
    (["tuning.batches=2", "tuning.validation_seed=1001"], "tuning.validation_seed = 1001 is the seed of the held-out"),
    (["tuning.seed=1001"], "tuning.seed = 1001 is tuning.holdout_seed + 1"),
    (["tuning.batches=2", "tuning.seed=1000"], "tuning.holdout_seed must differ from tuning.seed"),
    (["tuning.batches=2", f"tuning.seed={2**32 - 1}"], "is past 2^32 - 1"),
    (["tuning.batches=0"], "tuning.batches must be in [1, 64]"),
])
def test_the_seeds_rules(sets, message):
    with pytest.raises(ConfigError) as e:
        ng.load_config(PAPER, sets)
    assert message in str(e.value)


def test_one_batch_runs_no_validation():
    # the default: the validation seed may equal the batch seed, since no validation runs
    cfg = ng.load_config(PAPER, ["tuning.validation_seed=1"])
    assert cfg.tuning.batches == 1
