"""One XLA host device per CPU core: call before JAX is imported (no JAX import here)."""

from __future__ import annotations

import os
import sys

__all__ = ["use_host_devices"]


def use_host_devices(n: int | None = None) -> None:
    """Ask XLA for ``n`` host devices (default: one per core) so that sharding uses every core.

    Does nothing once JAX is imported (too late to take effect) or when ``XLA_FLAGS``
    already sets the count (an explicit choice wins). On a GPU host the GPUs stay the
    default devices.
    """
    if "jax" in sys.modules:
        return
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n or os.cpu_count() or 1}".strip()
