"""Compiled programs and the process's memory mappings.

XLA's CPU backend maps each compiled kernel's code and data into the process: about 5 to 20
mappings for a small program, hundreds for a rollout with the QP in its loop. Linux refuses a
process more than ``vm.max_map_count`` mappings (65530 by default), and XLA's compiler does not
survive the refusal: the process dies with a segmentation fault in the next compilation. A
long-lived process that compiles many different programs (a batch script over many configs, a
test session) therefore has to let go of the programs it no longer needs.
``free_programs_if_needed`` does that between jobs, only when the count is high, so that a
batch of configs of one shape keeps reusing its compiled programs.
"""

from __future__ import annotations

__all__ = ["free_programs_if_needed", "map_limit", "mappings"]


def mappings() -> int:
    """The number of memory mappings of this process (0 where /proc is not there)."""
    try:
        with open("/proc/self/maps", "rb") as f:
            return sum(1 for _ in f)
    except OSError:
        return 0


def map_limit() -> int | None:
    """``vm.max_map_count``, or None where the system does not say."""
    try:
        with open("/proc/sys/vm/max_map_count") as f:
            return int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def free_programs_if_needed(fraction: float = 0.5) -> bool:
    """Drop every compiled JAX program (``jax.clear_caches``) if this process holds more than
    ``fraction`` of the mappings the system allows; True if it did. Programs needed again are
    recompiled."""
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"fraction must be in [0, 1], got {fraction}")
    limit = map_limit()
    if limit is None or mappings() <= fraction * limit:
        return False
    import gc

    import jax

    jax.clear_caches()
    gc.collect()   # programs held only by garbage cycles go too
    return True
