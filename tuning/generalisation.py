"""Do the tuned gains hold on plants the tuner never saw? The tune report's held-out comparison.

Three gain sets (four where the tuned nonlinear gain is on) run on the same perturbed plants:

* ``start``: the config's own gains (Table 1 for ``configs/paper.toml``);
* ``start, k = 0``: the same with the nonlinear gain off, i.e. plain CMPC, the simplest
  alternative a control engineer has;
* ``tuned``: the tuner's;
* ``tuned, k = 0``: the tuner's with the nonlinear gain off (where it is on): what the
  nonlinear gain itself adds to the tuned gains.

Two plant sets, both drawn from seeds the tuner never saw and with the real quantisers:

* held out: ``tuning.holdout_n`` plants of ``[perturbations]`` from ``tuning.holdout_seed``;
* out of distribution: the same number from ``tuning.holdout_seed + 1`` with every
  perturbation range widened by ``OOD_FACTOR`` about its nominal value (:func:`widen`):
  plants outside the tuner's training ranges.

The verdict compares ``tuned`` with both alternatives on p95 settling time, p95 overshoot
and failure rate (pooled over every plant and distance).
"""

from __future__ import annotations

import numpy as np

from ngmpc_jax.config import Config, config_to_dict, nominal, replace
from ngmpc_jax.config import PERTURBATION_FAMILIES

__all__ = ["OOD_FACTOR", "widen", "generalisation", "generalisation_md", "CRITERIA"]

OOD_FACTOR = 1.5
GAIN_TIE = 0.01   # the nonlinear gain's verdict: a difference under 1 % of the k = 0 value (or 1 plant) is a tie
CRITERIA = (("settling_time_s", "p95", "p95 settling time [s]"), ("overshoot_pct", "p95", "p95 overshoot [%]"),
            ("failure_rate", None, "failure rate [%]"))


def widen(cfg: Config, factor: float = OOD_FACTOR) -> Config:
    """``cfg`` with every perturbation range widened by ``factor`` about its family's nominal value.

    uniform: both ends moved away from the nominal; normal and lognormal: the spread times
    ``factor``; choice: every value moved away from the nominal (integer families rounded);
    fixed values stay. Bounds of the families (e.g. a dead-zone is never negative) hold.
    """
    raw = config_to_dict(cfg)["perturbations"]
    changes = {}
    for fam, (_, lower, integer, _) in PERTURBATION_FAMILIES.items():
        d = raw.get(fam)
        if not isinstance(d, dict) or d["dist"] == "fixed":
            continue
        nu = float(nominal(fam))
        away = lambda x: max(lower, nu + factor * (x - nu))  # noqa: E731
        d = dict(d)
        if d["dist"] == "uniform":
            d["low"], d["high"] = away(d["low"]), away(d["high"])
            if integer:
                d["low"], d["high"] = int(np.floor(d["low"])), int(np.ceil(d["high"]))
        elif d["dist"] == "normal":
            d["std"] = factor * d["std"]
        elif d["dist"] == "lognormal":
            d["sigma"] = factor * d["sigma"]
        else:
            vals = [away(v) for v in d["values"]]
            d["values"] = [int(round(v)) for v in vals] if integer else vals
            if len(set(d["values"])) < len(d["values"]):  # rounding merged two values: keep them apart
                d["values"] = sorted(set(d["values"]) | {max(d["values"]) + 1})
                d["p"] = [1.0 / len(d["values"])] * len(d["values"])
        changes[f"perturbations.{fam}"] = d
    return replace(cfg, changes)


def _summary(cfg: Config, params, n: int, seed: int, progress: bool) -> dict:
    from .montecarlo import run_montecarlo, summarise

    return summarise(run_montecarlo(cfg, params, n, seed, progress=progress), controller="ng-cmpc",
                     config=cfg.source, package_version="")


def generalisation(cfg: Config, start, tuned, *, held_out: dict | None = None, progress: bool = False) -> dict:
    """Monte Carlo summaries of the gain sets (module docstring) on the held-out and the widened plants.

    ``held_out`` may pass summaries already run (``{"start": ..., "tuned": ...}``) so that the
    held-out plants of the report are not run twice.
    """
    t = cfg.tuning
    gains = {"start": start, "start, k = 0": start._replace(k=np.asarray(0.0)), "tuned": tuned}
    if np.any(np.asarray(tuned.k) != 0.0):
        gains["tuned, k = 0"] = tuned._replace(k=np.zeros_like(np.asarray(tuned.k)))
    wide = widen(cfg)
    out = {"held_out": {}, "ood": {}, "n": t.holdout_n, "seed": t.holdout_seed, "ood_seed": t.holdout_seed + 1,
           "ood_factor": OOD_FACTOR, "widened": sorted(k for k in config_to_dict(wide)["perturbations"]
                                                       if isinstance(config_to_dict(wide)["perturbations"][k], dict)
                                                       and config_to_dict(wide)["perturbations"][k]["dist"] != "fixed")}
    for name, p in gains.items():
        key = {"start": "start", "tuned": "tuned"}.get(name)
        if held_out is not None and key in held_out:
            out["held_out"][name] = held_out[key]
        else:
            out["held_out"][name] = _summary(cfg, p, t.holdout_n, t.holdout_seed, progress)
        out["ood"][name] = _summary(wide, p, t.holdout_n, t.holdout_seed + 1, progress)
    out["verdict"] = {where: _verdict(out[where]) for where in ("held_out", "ood")}
    if "tuned, k = 0" in gains:
        out["gain_verdict"] = {where: _gain_verdict(out[where]) for where in ("held_out", "ood")}
    return out


def _gain_verdict(s: dict) -> dict:
    """Per criterion: do the tuned gains do better with their nonlinear gain than with k = 0 (by more than
    ``GAIN_TIE`` of the k = 0 value)?"""
    out = {}
    for metric, stat, label in CRITERIA:
        t, t0 = _value(s["tuned"], metric, stat), _value(s["tuned, k = 0"], metric, stat)
        if stat is None:   # a failure rate: compared as counts of plants, and one plant's difference is no verdict
            n = max(1, s["tuned"]["n_scenarios"])
            c, c0 = round(t * n / 100.0), round(t0 * n / 100.0)
            d = c - c0 if abs(c - c0) > max(1, GAIN_TIE * c0) else 0
        else:
            tol = GAIN_TIE * abs(t0) if np.isfinite(t0) else 0.0
            d = (t - t0) if abs(t - t0) > tol else 0.0
        out[label] = "better" if d < 0 else ("worse" if d > 0 else "the same (within 1 % or 1 plant)")
    return out


def _value(summary: dict, metric: str, stat) -> float:
    if stat is None:
        return 100.0 * summary["failure_rate"]
    v = summary["metrics"][metric][stat]
    return np.inf if v is None else v


def _verdict(s: dict) -> dict:
    """Per criterion: does ``tuned`` beat both alternatives (strictly), tie, or lose?"""
    out = {}
    for metric, stat, label in CRITERIA:
        t = _value(s["tuned"], metric, stat)
        others = [_value(s[k], metric, stat) for k in ("start", "start, k = 0")]
        out[label] = "beats both" if all(t < o for o in others) else (
            "ties" if all(t <= o for o in others) else "does not beat both")
    return out


def generalisation_md(g: dict) -> list[str]:
    """The report's section (a list of Markdown lines)."""
    def fmt(v):
        return "never" if not np.isfinite(v) else f"{v:.3g}"

    L = ["## Generalisation: plants the tuner never saw", "",
         f"Each gain set on the same {g['n']} perturbed plants x every distance, pooled (real quantisers): held out "
         f"(seed {g['seed']}, the config's `[perturbations]`) and out of distribution (seed {g['ood_seed']}, every "
         f"range widened {g['ood_factor']:g}x about its nominal value: {', '.join(g['widened'])}). `start, k = 0` is "
         "plain CMPC with the start's other gains" + ("; `tuned, k = 0` the tuned gains with the nonlinear gain off."
                                                      if "gain_verdict" in g else "."), "",
         "| plants | gains | " + " | ".join(label for _, _, label in CRITERIA) + " |",
         "|---|---|" + "---|" * len(CRITERIA)]
    for where, title in (("held_out", "held out"), ("ood", "widened 1.5x")):
        for name, s in g[where].items():
            L.append(f"| {title} | {name} | " + " | ".join(fmt(_value(s, m, st)) for m, st, _ in CRITERIA) + " |")
    L.append("")
    for where, title in (("held_out", "On the held-out plants"), ("ood", "On the widened plants")):
        v = g["verdict"][where]
        L.append(f"{title} the tuned gains: " + "; ".join(f"{label} **{res}**" for label, res in v.items()) + ".")
    if "gain_verdict" in g:
        L.append("")
        for where, title in (("held_out", "On the held-out plants"), ("ood", "On the widened plants")):
            v = g["gain_verdict"][where]
            L.append(f"{title}, the tuned gains with their nonlinear gain against the same with k = 0: "
                     + "; ".join(f"{label} **{res}**" for label, res in v.items()) + ".")
    L.append("")
    return L
