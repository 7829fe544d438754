"""The tuner's parameter map and objective aggregation (first pieces of the tuning issue)."""

import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import ngmpc_jax as ng
from tuning.objective import LossWeights, aggregate, scenario_loss
from tuning.params import TuningSpace, to_params, to_theta


def test_round_trip_and_bounds(paper_cfg):
    space = TuningSpace()
    base = ng.params_from_config(paper_cfg)
    theta = to_theta(base, space)
    back = to_params(theta, base, space)
    for name in ("k", "e_max", "R", "alpha", "poles"):
        np.testing.assert_allclose(np.asarray(getattr(back, name)), np.asarray(getattr(base, name)), rtol=1e-9, atol=1e-12)
    # any theta lands inside the bounds, with sorted, distinct poles
    rng = np.random.default_rng(0)
    for _ in range(200):
        t = {k: jnp.asarray(rng.normal(0, 8, np.shape(v))) for k, v in theta.items()}
        p = to_params(t, base, space)
        for name in ("k", "e_max", "R", "alpha"):
            lo, hi = getattr(space, name)
            assert lo <= float(getattr(p, name)) <= hi
        poles = np.asarray(p.poles)
        assert np.all(np.diff(poles) > 0) and poles[0] > space.poles[0] and poles[-1] < space.poles[1]


def test_untuned_parameters_stay(paper_cfg):
    space = TuningSpace(tuned=("k", "R"))
    base = ng.params_from_config(paper_cfg)
    p = to_params({"k": jnp.asarray(0.3), "R": jnp.asarray(-1.0)}, base, space)
    assert float(p.alpha) == float(base.alpha) and np.array_equal(np.asarray(p.poles), np.asarray(base.poles))
    with pytest.raises(ValueError, match="tuning.R"):
        TuningSpace(R=(0.0, 1.0))
    with pytest.raises(ValueError, match="not tunable"):
        TuningSpace(tuned=("Np",))


def test_map_gradients(paper_cfg):
    space = TuningSpace()
    base = ng.params_from_config(paper_cfg)
    theta = to_theta(base._replace(poles=jnp.array([0.1, 0.3, 0.5, 0.7])), space)
    f = lambda t: jnp.concatenate([jnp.atleast_1d(x) for x in to_params(t, base, space)])  # noqa: E731
    check_grads(f, (theta,), order=1, modes=("fwd", "rev"))


def test_aggregations_against_numpy():
    rng = np.random.default_rng(1)
    x = rng.gamma(2.0, 1.0, 1000)
    assert float(aggregate(jnp.asarray(x), "mean")) == pytest.approx(x.mean())
    # CVaR at 0.9 of 1000 samples: mean of the 100 largest
    assert float(aggregate(jnp.asarray(x), "cvar", beta=0.9)) == pytest.approx(np.sort(x)[-100:].mean(), rel=1e-3)
    sm = float(aggregate(jnp.asarray(x), "smooth_max", tau=0.1))
    assert x.max() <= sm <= x.max() + 0.1 * np.log(x.size)
    with pytest.raises(ValueError):
        aggregate(jnp.asarray(x), "median")


def test_objective_gradient_through_the_rollout(paper_cfg, paper_design):
    plant, base, static, _ = paper_design
    space = TuningSpace(tuned=("k", "e_max", "R"))
    theta = to_theta(base, space)

    def objective(t):
        res = ng.rollout(ng.LoopSpec("ng-cmpc", static, 120, 0.01), to_params(t, base, space),
                         jnp.asarray([50.0, 100.0, 150.0]), plant)
        return aggregate(scenario_loss(res.smooth, LossWeights()), "cvar", beta=0.5)

    check_grads(objective, (theta,), order=1, modes=("fwd", "rev"), eps=1e-5, atol=1e-4, rtol=1e-4)
