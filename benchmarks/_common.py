"""Shared benchmark plumbing: host-device setup before JAX starts, timing, machine facts."""

from __future__ import annotations

import os
import platform
import statistics
import time


def force_host_devices(n: int | None) -> None:
    """Ask XLA for ``n`` host devices (default: one per core). Must run before JAX is imported."""
    from ngmpc_jax.hostdevices import use_host_devices

    use_host_devices(n)


def median_time(fn, repeats: int) -> tuple[float, list[float]]:
    """Median wall time of ``fn()`` over ``repeats`` calls (after the caller's warm-up)."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times


def caches_kb() -> dict:
    """``{"l1d_kb": .., "l2_kb": .., "l3_kb": ..}`` of core 0, from Linux's sysfs ({} elsewhere)."""
    from pathlib import Path

    out = {}
    for d in sorted(Path("/sys/devices/system/cpu/cpu0/cache").glob("index*")):
        try:
            level, kind, size = ((d / f).read_text().strip() for f in ("level", "type", "size"))
        except OSError:
            continue
        if kind == "Instruction" or not size.endswith("K"):
            continue
        out[f"l{level}{'d' if kind == 'Data' else ''}_kb"] = int(size[:-1])
    return out


def machine() -> dict:
    import jax

    return {
        **caches_kb(),
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "backend": jax.default_backend(),
        "jax": jax.__version__,
        "python": platform.python_version(),
    }


def emit(out: dict, as_json: bool, text: str) -> int:
    """Print one JSON line (``--json``) or the readable ``text``; return the exit code 0."""
    import json

    print(json.dumps(out) if as_json else text)
    return 0


def paper_design(config: str, overrides: list[str] | None = None):
    """``(cfg, plant, params, static, design)`` of a config (NG-CMPC), for the benchmarks."""
    import ngmpc_jax as ng

    cfg = ng.load_config(config, overrides or [])
    plant = ng.plant_from_config(cfg.plant)
    params = ng.params_from_config(cfg)
    static = ng.static_from_config(cfg)
    return cfg, plant, params, static, ng.make_design(plant, params, static)
