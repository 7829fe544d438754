"""Test settings: float64 everywhere (the package enables it) and strict dtype promotion."""

import os
from pathlib import Path

import jax
import pytest

import ngmpc_jax  # noqa: F401  (enables x64)
from ngmpc_jax.programs import free_programs_if_needed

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


# Tests that run in the slow pass only (``-m slow``). They were among the heaviest of the default
# suite (14-56 s each, --durations on 2026-12-22), which must stay under 15 minutes on a clean
# clone (CI's took 16 min on 2026-12-22); CI's slow pass runs them. Each leaves a lighter sibling
# in the default suite, named beside it.
SLOW_CASES = {
    # the same test on m1 (the same code without the QP in the loop)
    "tests/test_bumpless.py::test_verify_reads_files_without_the_starts_and_refuses_half_of_them[m3_rate]",
    "tests/test_export.py::test_whitespace_only_edits_are_accepted[m3_rate]",
    "tests/test_export.py::test_signed_files[m3_rate]",
    # m1 here; the QP path's C against the test vectors: test_bundle (m9_rate), test_safety (m3_rate)
    "tests/test_export.py::test_independent_implementation_reproduces_the_test_vectors[m3_rate]",
    # test_perturbation_ranges_from_a_step_log_recover_each_experiment (the same log path, ARX)
    "tests/test_calibrate_log.py::test_physics_plant_from_a_step_log_recovers_the_rig",
    # test_gradients_through_the_qp_at_active_constraints, test_rollout's gradient tests
    "tests/test_qp.py::test_rollout_gradient_with_qp_matches_finite_differences",
    # the central-difference gradient tests of test_tuning and test_tuning_pieces
    "tests/test_tuning.py::test_forward_and_reverse_gradients_agree",
    # test_compare's other compare runs
    "tests/test_compare.py::test_retract_moves_from_anywhere_in_the_stroke",
    # test_montecarlo_same_seed_same_summary_on_1_and_2_devices (the same Monte Carlo command)
    "tests/test_perturbations.py::test_unstable_scenarios_are_counted",
    # test_physics_closed_loop_matches_realtime_controller_loop, test_tuner_batch_runs_the_lugre_physics_plant
    "tests/test_identification.py::test_reproduce_paper_on_the_physics_plant",
}


@pytest.hookimpl(tryfirst=True)  # before -m selects: the mark must be there when it does
def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.nodeid in SLOW_CASES:
            item.add_marker(pytest.mark.slow)


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs():
    """Drop JAX's compiled programs after a test module once the process holds a quarter of the
    memory mappings Linux allows it. XLA's CPU backend maps every compiled kernel's code and data
    into the process (about 5 to 20 mappings for a small program, hundreds for the QP's), and
    Linux refuses more than vm.max_map_count (65530 by default) per process: CI's slow pass, one
    process for all its modules, reached it inside the 10^5-instance QP run and died with a
    segmentation fault in XLA's compiler (reproduced here: 65 529 mappings at the crash,
    2026-12-22; ngmpc_jax/programs.py). Below the quarter the programs stay, for the modules
    after it that use the same ones."""
    yield
    free_programs_if_needed(0.25)


@pytest.fixture(autouse=True)
def _free_compiled_programs_after_a_slow_test(request):
    """The slow checks compile dozens of programs each (every QP shape, every exported bundle),
    one of them tens of thousands of mappings' worth: after each of them, free them all."""
    yield
    if request.node.get_closest_marker("slow") is not None:
        jax.clear_caches()
