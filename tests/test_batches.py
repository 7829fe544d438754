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
    return _Search(seed, None, None, res, None, False, params, 0.0)


def test_choose_batch_never_keeps_gains_that_fail_everywhere():
    cfg = ng.load_config(PAPER, ["experiment.duration_s=3.0", "tuning.validation_n=16", "tuning.batches=2"])
    good = ng.params_from_config(cfg)
    # k_nl(e_max) = cosh(40 * 1) ~ 1e17, past the paper's Jury bound (2.96) by 17 orders: unstable on every plant
    bad = good._replace(k=np.float64(40.0), e_max=np.float64(1.0))
    for order in ((good, bad), (bad, good)):
        k, rows = choose_batch(cfg, [_fake(1, order[0], 0.5), _fake(2, order[1], 0.1)])
        i_bad = order.index(bad)
        assert rows[i_bad]["validation_failure_rate"] == 1.0
        assert rows[1 - i_bad]["validation_failure_rate"] < 1.0
        assert k == 1 - i_bad and [r["kept"] for r in rows] == [i == k for i in range(2)]
        assert [r["seed"] for r in rows] == [1, 2]


def test_the_validation_runs_the_batch_friction():
    cfg = ng.load_config(PAPER.parent / "physics.toml")
    assert cfg.tuning.batch_friction == "exact" and cfg.physics_plant.friction == "lugre"
    v = validation_config(cfg)
    assert v.physics_plant.friction == "exact" and v.montecarlo.envelope_scenarios == 0
    assert validation_config(ng.load_config(PAPER)).plant == ng.load_config(PAPER).plant


def test_the_kept_search_is_the_single_batch_tune_of_its_seed():
    cfg = ng.load_config(PAPER, SMALL + ["tuning.batches=2"])
    out = tune(cfg, progress=False, evaluate_holdout=False)
    assert [r["seed"] for r in out.batches] == [1, 2] and sum(r["kept"] for r in out.batches) == 1
    kept = next(r for r in out.batches if r["kept"])
    others = [r for r in out.batches if not r["kept"]]
    assert all(kept["validation_failure_rate"] <= r["validation_failure_rate"] for r in others)
    one = tune(replace(cfg, {"tuning.batches": 1, "tuning.seed": kept["seed"]}), progress=False,
               evaluate_holdout=False)
    assert one.batches is None
    for name in ("k", "e_max", "R", "alpha", "poles"):
        np.testing.assert_array_equal(getattr(out.tuned, name), getattr(one.tuned, name), err_msg=name)
    assert out.objective_tuned["loss"] == one.objective_tuned["loss"] == kept["objective"]
    assert out.timing["batches"] == 2 and out.timing["validation_s"] > 0
    # the report and the summary list the searches
    from tuning.report import report_md, summary_line, tune_summary

    md = report_md(out, "paper.toml")
    assert "## Searches" in md and md.count("| **yes** |") == 1
    assert "best of 2 batches on 8 validation plants" in summary_line(out, "x")
    d = json.loads(json.dumps(tune_summary(out)))
    assert [r["seed"] for r in d["batches"]] == [1, 2]


@pytest.mark.parametrize("sets, message", [
    (["tuning.batches=3", "tuning.holdout_seed=3"],
     "tuning.holdout_seed = 3 is the seed of one of the tuning.batches = 3 batches"),
    (["tuning.batches=2", "tuning.validation_seed=2"],
     "tuning.validation_seed = 2 is the seed of one of the tuning.batches = 2 batches"),
    (["tuning.batches=2", "tuning.validation_seed=1000"], "tuning.validation_seed must differ from tuning.holdout_seed"),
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
