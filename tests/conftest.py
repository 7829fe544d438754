"""Test settings: float64 everywhere (the package enables it) and strict dtype promotion."""

import os
from pathlib import Path

import jax
import pytest

import ngmpc_jax  # noqa: F401  (enables x64)
from ngmpc_jax.programs import free_programs_if_needed, map_limit, mappings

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


def on_host_devices(code: str, n: int = 2, timeout=None):
    """Run the Python source ``code`` in a fresh process with ``n`` forced host devices (the device
    count is fixed when JAX starts), from the repository root; the ``CompletedProcess``."""
    import subprocess
    import sys

    env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={n}"}
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, env=env,
                          timeout=timeout)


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
# suite (18-56 s each, --durations on 2026-12-22), which must stay under 15 minutes on a clean
# clone (CI's took 16 min on 2026-12-22); CI's slow pass runs them. Each leaves a sibling in the
# default suite that covers the same code, named beside it.
SLOW_CASES = {
    # the same test on m1 (the same code without the QP in the loop)
    "tests/test_bumpless.py::test_verify_reads_files_without_the_starts_and_refuses_half_of_them[m3_rate]",
    "tests/test_export.py::test_whitespace_only_edits_are_accepted[m3_rate]",
    "tests/test_export.py::test_signed_files[m3_rate]",
    # m1 here; the QP path with rate limits against an independent solver reading gains.json:
    # test_export's test_c_matches_the_realtime_controller, test_safety (m3_rate), test_bundle (m9_rate)
    "tests/test_export.py::test_independent_implementation_reproduces_the_test_vectors[m3_rate]",
    # forward mode: test_planted_parameters_are_recovered; reverse mode against central differences:
    # test_objective_gradient_matches_central_differences_full_horizon, test_tuning_pieces
    "tests/test_tuning.py::test_forward_and_reverse_gradients_agree",
    # The enumerations against the search (98, 33, 28, 21, 19 and 19 s of the default suite): N 1 and
    # rate limits (1-3-None, 3-2-rates5) stay, the rest run in the slow pass
    "tests/test_qp.py::test_the_enumerated_active_set_is_the_searchs[1-15-None]",
    "tests/test_qp.py::test_the_enumerated_active_set_is_the_searchs[4-3-None]",
    "tests/test_qp.py::test_the_enumerated_active_set_is_the_searchs[3-3-None]",
    "tests/test_qp.py::test_the_enumerated_active_set_is_the_searchs[2-3-None]",
    "tests/test_qp.py::test_the_enumerated_active_set_is_the_searchs[3-2-None]",
    "tests/test_qp.py::test_the_enumerated_active_set_is_the_searchs[2-2-rates4]",
    # float32 accuracy: rate limits at N 3 and N 1 stay
    "tests/test_qp.py::test_float32_accuracy_of_the_solver[False-3]",
    # hostile instances against enumeration: the rate-limited shapes and N 3, m 1 stay
    "tests/test_qp.py::test_exact_on_hostile_instances_against_enumeration[3-7-None]",
    "tests/test_qp.py::test_exact_on_hostile_instances_against_enumeration[3-3-None]",
    # 28 s of the default suite (14:21 on a clean clone, 2026-12-25): reading a schema-1 gain file (files of
    # the current schema are verified in the default suite)
    "tests/test_export.py::test_schema_1_is_read_for_one_constrained_sample",
    # the benchmarks' new modes (2026-12-25; 25 s and 15 s): test_loop_profile_smoke and
    # test_montecarlo_benchmark_smoke run the same benchmarks in the default suite
    "tests/test_benchmarks.py::test_loop_profile_of_the_gradient",
    "tests/test_benchmarks.py::test_montecarlo_benchmark_pinned_and_warm",
}


# Collected first (the slow pass's longest check; see pytest_collection_modifyitems).
FIRST = {"tests/test_qp.py::test_acceptance_1e5_hostile_instances"}


# Slow checks that run alone (``-m "slow and serial"``, one process, after the rest of the slow pass,
# which runs on two workers): they start several processes of their own, hold a real-time deadline
# or time a signal, so a second worker beside them would slow or fail them rather than finish sooner.
# A prefix names a whole module's slow tests or every case of one test.
SERIAL_PREFIXES = (
    "tests/test_run_loop.py::test_run_loop_holds_10_ms_for_60_s",   # 10 ms deadlines for 60 s
    "tests/test_distributed.py::",                                   # 2 and 3 processes, killed ones
    "tests/test_hostile_cli.py::test_signal",                        # signals at a moment of the run
    "tests/test_hostile_cli.py::test_sigint",
    "tests/test_hostile_cli.py::test_inherited_ignored_sigint",
    "tests/test_bounds.py::test_script_sigterm",
)


# Modules whose module-scoped fixtures are expensive (an exported bundle, a C build, a calibration
# log): xdist (--dist loadgroup) gives each of them whole to one worker, so that the fixture is
# built once, not on both; every other test goes to whichever worker is free.
GROUPED_MODULES = {"test_export.py", "test_bundle.py", "test_bumpless.py", "test_safety.py", "test_anti_hunting.py",
                   "test_run_loop.py", "test_calibrate_log.py", "test_compare.py"}


@pytest.hookimpl(tryfirst=True)  # before -m selects: the mark must be there when it does
def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.nodeid in SLOW_CASES:
            item.add_marker(pytest.mark.slow)
        if item.path.name in GROUPED_MODULES:
            item.add_marker(pytest.mark.xdist_group(item.path.stem))
        if item.nodeid.startswith(SERIAL_PREFIXES) and item.get_closest_marker("slow"):
            item.add_marker(pytest.mark.serial)
    # The longest slow check first (17 min of the slow pass's 35 on 2026-12-25, run last there): a
    # worker starts it while the other takes the rest, instead of running it alone at the end.
    items.sort(key=lambda item: item.nodeid not in FIRST)
    # An entry that names no test (a renamed test or parameter) would quietly move that test back
    # into the default suite: refuse it when the whole of tests/ is collected.
    whole = config.args in ([], ["tests"], ["tests/"]) and not config.getoption("keyword")
    missing = SLOW_CASES - {item.nodeid for item in items}
    if whole and missing:
        raise pytest.UsageError(f"conftest.SLOW_CASES names no collected test: {sorted(missing)}")
    unused = [x for x in SERIAL_PREFIXES if not any(i.nodeid.startswith(x) and i.get_closest_marker("slow")
                                                    for i in items)]
    if whole and unused:
        raise pytest.UsageError(f"conftest.SERIAL_PREFIXES names no collected slow test: {unused}")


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
    """After every test, note the mapping count for the end-of-run report; after a slow one, free
    every program: the slow checks compile dozens each (every QP shape, every exported bundle),
    one of them tens of thousands of mappings' worth."""
    yield
    count = mappings()
    _note_peak(count, request.node.nodeid)
    log = os.environ.get("NGMPC_MAPPINGS_LOG")
    if log:   # every test's count, for finding the one that maps the most
        with open(log, "a") as f:
            f.write(f"{count}\t{request.node.nodeid}\n")
    if request.node.get_closest_marker("slow") is not None:
        jax.clear_caches()


# The most memory mappings any test left this process with (sampled after each test), reported at
# the end of the run (from each xdist worker), with the test after which it was taken, so that a run
# that comes near the limit says so and names the test. NGMPC_MAPPINGS_LOG=FILE appends every
# test's count to FILE.
_PEAK_MAPPINGS = [0, ""]


def _note_peak(count: int, nodeid: str) -> None:
    if count > _PEAK_MAPPINGS[0]:
        _PEAK_MAPPINGS[:] = [count, nodeid]


def pytest_sessionfinish(session):
    if hasattr(session.config, "workeroutput"):   # an xdist worker: hand the figure to the controller
        session.config.workeroutput["peak_mappings"] = list(_PEAK_MAPPINGS)


def pytest_testnodedown(node, error):
    _note_peak(*getattr(node, "workeroutput", {}).get("peak_mappings", [0, ""]))


def pytest_terminal_summary(terminalreporter):
    limit = map_limit()
    if _PEAK_MAPPINGS[0] and limit:
        peak, nodeid = _PEAK_MAPPINGS
        terminalreporter.write_line(f"memory mappings: at most {peak} of vm.max_map_count {limit} in one process "
                                    f"({100 * peak / limit:.0f} %), after {nodeid}", red=peak > 0.5 * limit)
