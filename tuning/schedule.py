"""A gain schedule over step distance: one parameter set per group of distances.

The paper's NG-CMPC uses one set of k, e_max, R, alpha and observer poles for every move. A
schedule gives each group of step distances its own set (the controller picks the set by
the move it is asked to make), so the tuned numbers grow with the groups: 8 for one group,
16 for two, 32 for four. It is the parameter set on which black-box search is expected to
degrade with dimension, and on which :mod:`benchmarks.tuners` measures how each method
scales (``--schedule G``).

:class:`ScheduledProblem` has the interface the tuners use (``theta0``, ``data``, ``loss``,
``certified``): ``theta`` is ``{group name: that group's theta}``, each group a
:class:`tuning.problem.TuningProblem` on its distances with the same plants (same
``tuning.seed``), and the objective is the scenario-weighted mean of the groups' objectives,
so with one group it is exactly the plain problem's. A candidate is certified when every
group's set is. A population of schedules is evaluated like any population, sharded over the
devices (:func:`tuning.population.batched_loss`). The gain file holds one parameter set; exporting a schedule is not
supported yet (a schedule is a tuning and benchmarking study today).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ngmpc_jax.config import Config, ConfigError, replace

from .problem import TuningProblem, make_problem

__all__ = ["ScheduledProblem", "make_schedule", "split_distances"]


def split_distances(distances, groups: int) -> list[list[float]]:
    """``distances`` (sorted) in ``groups`` contiguous groups of equal size."""
    d = sorted(float(x) for x in distances)
    if groups < 1 or len(d) % groups:
        raise ConfigError(f"a schedule of {groups} groups needs a number of experiment.distances_mm divisible by "
                          f"{groups}, got {len(d)}")
    n = len(d) // groups
    return [d[i * n:(i + 1) * n] for i in range(groups)]


@dataclasses.dataclass(frozen=True)
class ScheduledProblem:
    parts: tuple[TuningProblem, ...]
    names: tuple[str, ...]
    weights: tuple[float, ...]     # each group's share of the scenarios

    def theta0(self) -> dict:
        return {n: p.theta0() for n, p in zip(self.names, self.parts)}

    def data(self) -> dict:
        """The groups' batches stacked on a leading group axis (the groups differ only in their
        distances, so one rollout, ``jax.vmap``-ed over the groups, evaluates them all)."""
        return jax.tree.map(lambda *xs: jnp.stack(xs), *[p.data() for p in self.parts])

    def loss(self, theta, data) -> tuple:
        """``(objective, Terms with a leading group axis)`` (traceable)."""
        thetas = jax.tree.map(lambda *xs: jnp.stack(xs), *[theta[n] for n in self.names])
        losses, terms = jax.vmap(self.parts[0].loss)(thetas, data)
        return jnp.dot(jnp.asarray(self.weights, losses.dtype), losses), terms

    def certified(self, terms):
        return jnp.all(self.parts[0].certified(terms))

    def params(self, theta) -> dict:
        return {n: p.params(theta[n]) for n, p in zip(self.names, self.parts)}

    def blocks(self):
        """The objective's separable structure (:class:`tuning.population.Blocks`): each group's
        loss and certificate depend on that group's parameter set only."""
        from .population import Blocks, flatten

        def values(terms):   # (P, G) losses and certificates
            return np.asarray(terms.loss, np.float64), np.asarray(self.parts[0].certified(terms), bool)

        return Blocks(tuple(flatten(p.theta0()).size for p in self.parts), self.weights, values)


def make_schedule(cfg: Config, groups: int, **kw) -> ScheduledProblem:
    """The schedule of ``groups`` distance groups over ``cfg.experiment.distances_mm``
    (``kw`` as :func:`tuning.problem.make_problem`'s)."""
    if cfg.experiment.profile:
        raise ConfigError("a gain schedule is over experiment.distances_mm; experiment.profile is set (one "
                          "experiment of several steps): remove it, or tune without a schedule")
    split = split_distances(cfg.experiment.distances_mm, groups)
    parts = tuple(make_problem(replace(cfg, {"experiment.distances_mm": g}), **kw) for g in split)
    names = tuple("d" + "-".join(f"{x:g}" for x in g) for g in split)
    first = parts[0]
    for p in parts[1:]:   # one traced loss serves every group: only the distances may differ
        if (p.batch.size != first.batch.size or p.batch.pstatic != first.batch.pstatic
                or p.batch.max_delay != first.batch.max_delay):
            raise ConfigError("a gain schedule's groups must have the same plants (same tuning.n_plants and seed)")
    sizes = np.array([p.batch.size for p in parts], np.float64)
    return ScheduledProblem(parts, names, tuple(float(x) for x in sizes / sizes.sum()))
