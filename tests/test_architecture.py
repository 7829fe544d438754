"""The shape of the code: one controller interface and registry, one harness, no upward imports,
small modules; a sixth controller added by one module and one registry line."""

import ast
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import ngmpc_jax as ng
from ngmpc_jax import controllers

from .conftest import PAPER, ROOT, on_host_devices
from .example_controller import PD

PACKAGES = {"ngmpc_jax": set(), "tuning": {"ngmpc_jax"}, "ngmpc_cli": {"ngmpc_jax", "tuning"}}


def _imports(path: Path) -> set:
    tree = ast.parse(path.read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module.split(".")[0])
    return out


@pytest.mark.parametrize("package", list(PACKAGES))
def test_no_package_imports_a_layer_above_it(package):
    """ngmpc_jax (the library) <- tuning <- ngmpc_cli (the command): never upward."""
    ours = set(PACKAGES)
    for f in (ROOT / package).rglob("*.py"):
        bad = (_imports(f) & ours) - PACKAGES[package] - {package}
        assert not bad, f"{f.relative_to(ROOT)} imports {sorted(bad)}"


def test_every_module_is_small():
    sizes = {str(f.relative_to(ROOT)): len(f.read_text().splitlines())
             for p in PACKAGES for f in (ROOT / p).rglob("*.py")}
    big = {k: v for k, v in sizes.items() if v >= 500}
    assert not big, big


def test_the_registry_names_every_controller_once():
    assert controllers.names() == ["ng-cmpc", "cmpc", "mpc", "pi", "pfc-o"]
    assert controllers.names(exportable=True) == ["ng-cmpc", "cmpc"]
    with pytest.raises(ValueError):
        controllers.register(controllers.get("pi"))


@pytest.fixture
def pd_registered():
    controllers.register(PD("pd", "PD"))
    yield controllers.get("pd")
    controllers.REGISTRY.pop("pd")


def test_a_sixth_controller_runs_everywhere_the_registry_reaches(pd_registered, tmp_path, capsys):
    """One module (tests/example_controller.py) and one registry line: the harness, simulate and
    the command line take it; its step response equals a plain NumPy loop of its law."""
    from ngmpc_cli.main import main
    from ngmpc_jax.experiment import simulate

    cfg = ng.load_config(PAPER, ["experiment.duration_s=4"])
    out = simulate(cfg, controller="pd", trajectories=True)
    y_jax = np.asarray(out["results"][0]["y_mm"])
    # the law in NumPy against the nominal plant (eq. 1)
    Ap, Bp, Cp = (np.asarray(x, np.float64) for x in (cfg.plant.Ap, cfg.plant.Bp, cfg.plant.Cp))
    r, xp, e_prev, ys = cfg.experiment.distances_mm[0], np.zeros(3), 0.0, []
    for _ in range(cfg.steps):
        y = float(Cp @ xp)
        e = r - y
        u = 0.0 if abs(e) < 0.05 else min(max(4.0 * e + 0.05 * (e - e_prev) / 0.01, -255.0), 255.0)
        e_prev = e
        xp = Ap @ xp + Bp * u
        ys.append(y)
    np.testing.assert_allclose(y_jax, ys, rtol=0, atol=1e-9)
    rc = main(["simulate", str(PAPER), "--controller", "pd", "--json", "--set", "experiment.duration_s=2"])
    assert rc == 0 and '"controller": "pd"' in capsys.readouterr().out


@pytest.mark.slow  # 18 s, a fresh process; NG-CMPC's own device-count test (test_rollout) stays in the default suite
def test_baselines_shard_like_ng_cmpc_bit_for_bit():
    """PI and PFC-O on perturbed plants over 2 host devices equal 1 device, bit for bit (a fresh
    process: the device count is fixed when JAX starts)."""
    code = """
import jax, jax.numpy as jnp, numpy as np
import ngmpc_jax as ng
from ngmpc_jax import controllers
from ngmpc_jax.scenarios import draw_scenarios, perturbation_arrays, perturbation_static, simulated_plant
assert len(jax.devices()) == 2
cfg = ng.load_config(%r, ["experiment.duration_s=3"])
scen = draw_scenarios(cfg, 37, 5)
ps = perturbation_static(cfg, scen)
nd = len(cfg.experiment.distances_mm)
pert = jax.tree.map(lambda x: jnp.repeat(x, nd, axis=0), perturbation_arrays(scen, 0))
dist = np.tile(cfg.experiment.distances_mm, scen.n)
for name in ("pi", "pfc-o", "ng-cmpc"):
    loop = ng.LoopSpec.from_config(cfg, name, dtype="float32", smooth=False)
    p = loop.controller.params(cfg)
    runs = [ng.rollout(loop, p, dist, simulated_plant(cfg, scen, nd), ng.plant_from_config(cfg.plant),
                       perturbation=pert, perturbation_static=ps, devices=d) for d in (jax.devices()[:1], jax.devices())]
    for a, b in zip(jax.tree.leaves(runs[0].metrics), jax.tree.leaves(runs[1].metrics)):
        assert np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True), name
print("ok")
""" % str(PAPER)
    p = on_host_devices(code)
    assert p.returncode == 0 and p.stdout.strip() == "ok", p.stderr[-2000:]


def test_one_loop_spec_from_the_config():
    cfg = ng.load_config(PAPER)
    loop = ng.LoopSpec.from_config(cfg, "pfc-o")
    assert (loop.steps, loop.Ts, loop.band, loop.dtype) == (cfg.steps, cfg.plant.Ts, cfg.experiment.settling_band,
                                                            cfg.experiment.dtype)
    assert hash(loop) == hash(ng.LoopSpec.from_config(cfg, "pfc-o"))
    res = ng.rollout(loop, loop.controller.params(cfg), jnp.asarray([50.0]), ng.plant_from_config(cfg.plant))
    assert np.isfinite(float(res.metrics.rise_time_s[0]))
