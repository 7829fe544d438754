"""Test settings: float64 everywhere (the package enables it) and strict dtype promotion."""

import os
from pathlib import Path

import jax
import pytest

import ngmpc_jax  # noqa: F401  (enables x64)

jax.config.update("jax_numpy_dtype_promotion", "strict")

# On CI (CI=true) the property tests draw a fixed set of examples: a clean clone has no example
# database, and a red build must not depend on the draw. Locally they stay random (and remember
# failures). A local random run once found a QP instance (seed 1375, m 6, no rates) that the old
# solver got wrong; it is in tests/data/qp_hard_cases.json and test_qp.py checks it.
from hypothesis import settings as _hyp_settings  # noqa: E402

_hyp_settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
    _hyp_settings.load_profile("ci")

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper.toml"


@pytest.fixture(scope="session")
def paper_cfg():
    return ngmpc_jax.load_config(PAPER)


@pytest.fixture(scope="session")
def paper_design(paper_cfg):
    plant = ngmpc_jax.plant_from_config(paper_cfg.plant)
    params = ngmpc_jax.params_from_config(paper_cfg)
    static = ngmpc_jax.static_from_config(paper_cfg)
    return plant, params, static, ngmpc_jax.make_design(plant, params, static)


# Parametrisations that run in the slow pass only (``-m slow``): the default suite keeps the same
# test on its other case (m1: the same code without the QP in the loop). They
# were among the heaviest of the default suite (20-32 s each, --durations on 2026-12-22), which
# must stay under 15 minutes on a clean clone; CI's slow pass runs them.
SLOW_CASES = {
    "tests/test_bumpless.py::test_verify_reads_files_without_the_starts_and_refuses_half_of_them[m3_rate]",
    "tests/test_export.py::test_whitespace_only_edits_are_accepted[m3_rate]",
    "tests/test_export.py::test_signed_files[m3_rate]",
}


@pytest.hookimpl(tryfirst=True)  # before -m selects: the mark must be there when it does
def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.nodeid in SLOW_CASES:
            item.add_marker(pytest.mark.slow)


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs():
    """Drop JAX's compiled programs after each test module. XLA's CPU backend maps every compiled
    kernel's code and data into the process (about 20 mappings for a small program, hundreds for
    the QP's), and Linux refuses more than vm.max_map_count (65530 by default) per process: CI's
    slow pass, one process for all its modules, reached it inside the 10^5-instance QP run and
    died with a segmentation fault in XLA's compiler (reproduced here: 65 529 mappings at the
    crash, 2026-12-22; ngmpc_jax/programs.py). Clearing the caches unmaps them; a module that
    needs a program again recompiles it."""
    yield
    jax.clear_caches()


@pytest.fixture(autouse=True)
def _free_compiled_programs_after_a_slow_test(request):
    """The slow checks compile dozens of programs each (every QP shape, every exported bundle):
    after each of them, free them (see above)."""
    yield
    if request.node.get_closest_marker("slow") is not None:
        jax.clear_caches()
