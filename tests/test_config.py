"""The configuration package: the walker against the schema, ``replace``, and round trips."""

import dataclasses
import glob
import re

import numpy as np
import pytest

from ngmpc_jax.config import (SECTIONS, Config, ConfigError, GridConfig, PERTURBATION_FAMILIES, TuningWeights,
                              config_to_dict, load_config, parse_config, replace)
from ngmpc_jax.config.values import _num, _predicate

CONFIGS = sorted(glob.glob("configs/*.toml"))
PAPER = "configs/paper.toml"

# Sub-tables of [tuning], walked as sections of their own.
NESTED = {"tuning.weights": TuningWeights, "tuning.grid": GridConfig}


def _numeric_fields():
    """``(section, class, field)`` of every numeric field with a range rule (nested tables included)."""
    out = []
    for name, cls in [(n, c) for n, (c, _) in SECTIONS.items()] + list(NESTED.items()):
        for f in dataclasses.fields(cls):
            if isinstance(f.metadata.get("rule"), str) and f.metadata.get("kind") is None:
                out.append((name, cls, f))
    return out


def _outside(rule: str, integer: bool) -> list:
    """Values just outside each end of a rule."""
    m = re.fullmatch(r"(>=|>|<=|<) (\S+)", rule)
    step = 1 if integer else 1e-9
    if m:
        x = _num(m.group(2))
        return [x - step if m.group(1) == ">=" else x if m.group(1) == ">" else x + step if m.group(1) == "<=" else x]
    m = re.fullmatch(r"([\[(])(\S+), (\S+)([\])])", rule)
    lo, hi = _num(m.group(2)), _num(m.group(3))
    below = lo - step if m.group(1) == "[" else lo
    above = hi + step if m.group(4) == "]" else hi
    return [below, above]


def test_every_default_satisfies_its_own_rule():
    for section, cls, f in _numeric_fields():
        d = f.default
        if d is dataclasses.MISSING or d is None:
            continue
        test = _predicate(f.metadata["rule"])[0]
        values = d if isinstance(d, tuple) else (d,)
        assert all(test(x) for x in values), (section, f.name, d)
    for section, (cls, _) in SECTIONS.items():
        for f in dataclasses.fields(cls):
            rule = f.metadata.get("rule")
            if isinstance(rule, tuple) and f.metadata.get("kind") is None:
                assert f.default in rule, (section, f.name)
    for name, (nominal, lower, integer, _) in PERTURBATION_FAMILIES.items():
        assert nominal >= lower and isinstance(nominal, int) == integer, name


def test_defaults_are_a_valid_config():
    """A config of its required keys only parses to the schema's defaults everywhere else."""
    p = load_config(PAPER).plant   # a 3-state plant, as pfc_o.observer_poles' default needs
    raw = {"plant": {"Ap": [list(r) for r in p.Ap], "Bp": list(p.Bp), "Cp": list(p.Cp)},
           "mpc": {}, "observer": {"poles": [0.1, 0.2, 0.3, 0.4]}, "nonlinear_gain": {}, "experiment": {}}
    cfg = parse_config(raw)
    for section, (cls, _) in SECTIONS.items():
        if section in ("plant", "observer"):
            continue
        assert getattr(cfg, section) == cls(), section
    assert cfg.plant == dataclasses.replace(p, Ap=p.Ap, Bp=p.Bp, Cp=p.Cp)


@pytest.mark.parametrize("section,cls,f", _numeric_fields(), ids=lambda x: getattr(x, "name", str(x)))
def test_just_outside_each_range_is_refused_naming_the_key(section, cls, f):
    cfg = load_config(PAPER)
    integer = f.type.startswith("int")
    pair = f.type == "tuple[float, float]"
    key = f"{section}.{f.name}"
    for bad in _outside(f.metadata["rule"], integer):
        if integer:
            bad = int(bad)
        if pair:
            ok = getattr(cfg.tuning, f.name)
            value = [bad, ok[1]] if bad < ok[0] else [ok[0], bad]
        elif f.type == "tuple[tuple[float, ...], ...]":
            value = [list(row) for row in _plain_default(cfg, section, f)]
            value[0][0] = bad
        elif f.type.startswith("tuple"):
            value = [bad] + list(_plain_default(cfg, section, f))[1:]
        else:
            value = bad
        with pytest.raises(ConfigError) as exc:
            replace(cfg, {key: value})
        msg = str(exc.value)
        assert "\n" not in msg and msg.startswith(key), (key, value, msg)


def _plain_default(cfg, section, f):
    head, _, rest = section.partition(".")
    obj = getattr(cfg, head)
    if rest:
        obj = getattr(obj, rest)
    return getattr(obj, f.name)


def test_replace_edits_and_validates_again():
    cfg = load_config(PAPER)
    new = replace(cfg, {"mpc.R": 0.2, "observer.poles": np.array([0.1, 0.2, 0.3, 0.4]),
                        "tuning.weights.itae": 2.0, "perturbations.delay": 1})
    assert new.mpc.R == 0.2 and new.observer.poles == (0.1, 0.2, 0.3, 0.4)
    assert new.tuning.weights.itae == 2.0 and new.perturbations.get("delay").value == 1.0
    assert new.source == cfg.source and new.nonlinear_gain == cfg.nonlinear_gain
    assert cfg.mpc.R == 0.1   # the original is untouched
    with pytest.raises(ConfigError, match=r"^mpc\.R must be > 0, got -1$"):
        replace(cfg, {"mpc.R": -1.0})
    with pytest.raises(ConfigError, match=r"^observer\.poles\[1\] must be inside the open unit disk"):
        replace(cfg, {"observer.poles": [0.1, 1.0, 0.3, 0.4]})
    with pytest.raises(ConfigError, match=r"^mpc\.foo is not a known key"):
        replace(cfg, {"mpc.foo": 1})
    with pytest.raises(ConfigError, match=r"^tuning\.weights\.foo is not a known key"):
        replace(cfg, {"tuning.weights.foo": 1})
    with pytest.raises(ConfigError, match=r"^bogus\.R: unknown section"):
        replace(cfg, {"bogus.R": 1})
    with pytest.raises(ConfigError, match=r"^mpc: expected section\.key"):
        replace(cfg, {"mpc": 1})


@pytest.mark.parametrize("path", CONFIGS)
def test_config_to_dict_round_trips(path):
    cfg = load_config(path)
    again = parse_config(config_to_dict(cfg), source=cfg.source)
    assert isinstance(again, Config) and again == cfg
    assert config_to_dict(again) == config_to_dict(cfg)


def test_tuning_settings_are_views_of_the_config():
    from tuning.objective import ObjectiveSettings
    from tuning.params import TuningSpace
    from tuning.tuner import OptimiserSettings

    from ngmpc_jax.config import TuningConfig

    t = TuningConfig()
    for view in (TuningSpace, OptimiserSettings, ObjectiveSettings):
        for f in dataclasses.fields(view):
            if f.name in TuningConfig.__dataclass_fields__:
                assert f.default == getattr(t, f.name) and f.metadata == TuningConfig.__dataclass_fields__[
                    f.name].metadata, (view.__name__, f.name)
    cfg = load_config(PAPER, ["tuning.steps=7", "tuning.R=[0.01, 1.0]"])
    assert OptimiserSettings.from_config(cfg.tuning).steps == 7
    assert TuningSpace.from_config(cfg.tuning).R == (0.01, 1.0)
    with pytest.raises(ConfigError, match=r"^tuning\.R must be \[low, high\] with low > 0"):
        TuningSpace(R=(0.0, 1.0))


def test_start_position_and_retract_moves_are_validated():
    """experiment.start_mm: inside the stroke; every distance a non-zero move that ends inside the
    stroke and the reference range; with start 0 the old rule (0, stroke] holds unchanged."""
    cfg = load_config(PAPER)
    new = replace(cfg, {"experiment.start_mm": 150.0, "experiment.distances_mm": [-50.0, -150.0, 50.0]})
    assert new.experiment.start_mm == 150.0
    with pytest.raises(ConfigError, match=r"^experiment\.start_mm must be inside the stroke \[0, 200\] mm, got 250$"):
        replace(cfg, {"experiment.start_mm": 250.0})
    with pytest.raises(ConfigError, match=r"^experiment\.distances_mm\[1\] must be non-zero"):
        replace(cfg, {"experiment.start_mm": 100.0, "experiment.distances_mm": [-50.0, 0.0]})
    with pytest.raises(ConfigError, match=r"^experiment\.distances_mm\[0\] must be non-zero.*got -120$"):
        replace(cfg, {"experiment.start_mm": 100.0, "experiment.distances_mm": [-120.0]})
    with pytest.raises(ConfigError, match=r"^experiment\.distances_mm\[0\] must be in \(0, 200\] mm"):
        replace(cfg, {"experiment.distances_mm": [-50.0]})


def test_a_reference_profile_is_validated():
    cfg = load_config(PAPER)
    ok = replace(cfg, {"experiment.profile": [[0.0, 50.0], [5.0, 150.0], [10.0, 30.0]]})
    assert ok.experiment.profile == ((0.0, 50.0), (5.0, 150.0), (10.0, 30.0))
    for prof, needle in [([[1.0, 50.0]], r"^experiment\.profile\[0\] must be to start at time 0"),
                         ([[0.0, 50.0], [0.01, 60.0]], r"^experiment\.profile\[1\] must be at least 2 samples"),
                         ([[0.0, 50.0], [5.0, 50.0]], r"^experiment\.profile\[1\] must be a move"),
                         ([[0.0, 250.0]], r"^experiment\.profile\[0\] must be a move .* inside the stroke"),
                         ([[0.0, 50.0], [30.0, 60.0]], r"^experiment\.profile\[1\] must be at least 2 samples before the end"),
                         ([[0.0]], r"^experiment\.profile\[0\] must have 2 entries"),
                         (5, r"^experiment\.profile must be a list of \[time_s, r_mm\] pairs")]:
        with pytest.raises(ConfigError, match=needle):
            replace(cfg, {"experiment.profile": prof})


def test_set_reaches_a_sub_table_and_leaves_the_raw_tables_alone():
    """``--set tuning.weights.overshoot=3`` sets that weight (the rest of [tuning.weights] kept), a sub-table
    that is not yet in the file is created, and the caller's dictionaries are not changed; a key under a value
    that is not a table is refused, naming it."""
    from ngmpc_jax.config.toml_io import apply_overrides

    raw = {"tuning": {"steps": 5, "weights": {"hunting": 10.0, "overshoot": 1.0}}, "mpc": {"R": 0.1}}
    out = apply_overrides(raw, ["tuning.weights.overshoot=3", "tuning.grid.k=[1.0, 2.0]", "mpc.R=0.2"])
    assert out == {"tuning": {"steps": 5, "weights": {"hunting": 10.0, "overshoot": 3}, "grid": {"k": [1.0, 2.0]}},
                   "mpc": {"R": 0.2}}
    assert raw == {"tuning": {"steps": 5, "weights": {"hunting": 10.0, "overshoot": 1.0}}, "mpc": {"R": 0.1}}
    with pytest.raises(ConfigError, match=r"tuning\.steps is not a section"):
        apply_overrides(raw, ["tuning.steps.x=1"])
    with pytest.raises(ConfigError, match="section.key"):
        apply_overrides(raw, ["tuning=1"])
    with pytest.raises(ConfigError, match="section.key"):
        apply_overrides(raw, ["tuning..weights=1"])
    cfg = load_config("configs/physics.toml", ["tuning.weights.overshoot=3.5"])
    assert cfg.tuning.weights.overshoot == 3.5 and cfg.tuning.weights.hunting == 10.0
    # replace() walks dotted keys the same way
    assert replace(cfg, {"tuning.weights.overshoot": 2.0}).tuning.weights.overshoot == 2.0
    with pytest.raises(ConfigError, match=r"^mpc\.R\.x: mpc\.R is not a table$"):
        replace(cfg, {"mpc.R.x": 1.0})
