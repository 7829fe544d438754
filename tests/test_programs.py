"""ngmpc_jax.programs: the process's memory mappings, and freeing compiled programs."""

import gc
import sys

import jax
import jax.numpy as jnp
import pytest

from ngmpc_jax import programs

linux = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")


def _compile_distinct(n):
    for i in range(n):
        jax.jit(lambda x, i=i: jnp.sin(x * (i + 1)).sum() + jnp.cos(x).max())(jnp.ones(37 + i)).block_until_ready()


@linux
def test_mappings_and_the_limit_are_what_proc_says():
    with open("/proc/sys/vm/max_map_count") as f:
        assert programs.map_limit() == int(f.read())
    before = programs.mappings()
    with open("/proc/self/maps") as f:
        direct = len(f.readlines())
    after = programs.mappings()
    assert min(before, after) - 20 <= direct <= max(before, after) + 20, (before, direct, after)


@linux
def test_compiled_programs_are_freed():
    jax.clear_caches()
    gc.collect()
    base = programs.mappings()
    _compile_distinct(40)
    grown = programs.mappings()
    assert grown - base >= 80, (base, grown)   # each compiled program maps its kernels
    assert programs.free_programs_if_needed(fraction=1.0) is False
    assert programs.mappings() > grown - (grown - base) // 2   # nothing freed
    assert programs.free_programs_if_needed(fraction=0.0) is True
    assert programs.mappings() < grown - (grown - base) // 2, (base, grown, programs.mappings())


@pytest.mark.parametrize("count, limit, fraction, freed", [
    (32_765, 65_530, 0.5, False), (32_766, 65_530, 0.5, True), (16_383, 65_530, 0.25, True),
    (16_382, 65_530, 0.25, False), (10**6, None, 0.5, False), (0, 65_530, 0.5, False)])
def test_the_threshold(monkeypatch, count, limit, fraction, freed):
    """Frees exactly when the count is above fraction x limit; never where the limit is unknown."""
    calls = []
    monkeypatch.setattr(programs, "mappings", lambda: count)
    monkeypatch.setattr(programs, "map_limit", lambda: limit)
    monkeypatch.setattr(jax, "clear_caches", lambda: calls.append(1))
    assert programs.free_programs_if_needed(fraction) is freed
    assert len(calls) == int(freed)


def test_no_proc_means_no_count_and_no_limit(monkeypatch):
    def refuse(*a, **k):
        raise FileNotFoundError(a[0])

    monkeypatch.setattr("builtins.open", refuse)
    assert programs.mappings() == 0 and programs.map_limit() is None
    monkeypatch.undo()
    with pytest.raises(ValueError, match="fraction"):
        programs.free_programs_if_needed(1.5)
