"""ngmpc_jax.programs: the process's memory mappings, and freeing compiled programs."""

import sys

import jax
import jax.numpy as jnp
import pytest

from ngmpc_jax import programs

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")


def _compile_distinct(n):
    for i in range(n):
        jax.jit(lambda x, i=i: jnp.sin(x * (i + 1)).sum() + jnp.cos(x).max())(jnp.ones(37 + i)).block_until_ready()


def test_mappings_and_the_limit_are_what_proc_says():
    with open("/proc/sys/vm/max_map_count") as f:
        assert programs.map_limit() == int(f.read())
    before = programs.mappings()
    with open("/proc/self/maps") as f:
        direct = len(f.readlines())
    assert abs(programs.mappings() - direct) <= 2 and abs(before - direct) <= 2


def test_programs_are_freed_only_above_the_fraction():
    jax.clear_caches()
    base = programs.mappings()
    _compile_distinct(40)
    grown = programs.mappings()
    assert grown - base >= 100, (base, grown)   # each compiled program maps its kernels
    assert programs.free_programs_if_needed(fraction=1.0) is False
    assert programs.mappings() > grown - (grown - base) // 2   # nothing freed
    assert programs.free_programs_if_needed(fraction=0.0) is True
    assert programs.mappings() < grown - (grown - base) // 2, (base, grown, programs.mappings())
