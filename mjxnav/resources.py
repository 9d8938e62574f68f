"""Memory estimates before allocating: refuse a size that cannot fit with one line naming the
estimate and the limit, instead of a RESOURCE_EXHAUSTED (or minutes of swapping) later.

The limit is the free memory of the device JAX computes on: on a GPU its memory statistics
(`bytes_limit - bytes_in_use`) when the backend reports them, else (and on the CPU) the host's
available memory (MemAvailable of /proc/meminfo, or os.sysconf's free pages)."""

from __future__ import annotations

import os
from pathlib import Path

import jax

SAFETY_FACTOR = 2.0
"""Estimates are of the arrays a program keeps; XLA's temporaries and copies come on top."""


class TooLarge(ValueError):
    """A requested size whose memory estimate exceeds the limit."""


def host_available_bytes() -> int | None:
    """Available host memory in bytes (MemAvailable, else free pages), None if unknown."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def device_available_bytes() -> tuple[int | None, str]:
    """(free bytes, where the figure comes from) of JAX's first device."""
    device = jax.devices()[0]
    if device.platform != "cpu":
        try:
            stats = device.memory_stats() or {}
        except Exception:  # noqa: BLE001 - some backends do not implement it
            stats = {}
        if "bytes_limit" in stats:
            return stats["bytes_limit"] - stats.get("bytes_in_use", 0), f"{device.platform} memory"
    return host_available_bytes(), "available RAM"


def gib(n: float) -> str:
    return f"{n / 2**30:.3g} GiB"


def check_fits(estimate_bytes: float, what: str) -> None:
    """TooLarge (one line: `what`, the estimate with its safety factor, and the limit) unless
    `estimate_bytes * SAFETY_FACTOR` fits the device's free memory; nothing when it is unknown."""
    need = estimate_bytes * SAFETY_FACTOR
    limit, where = device_available_bytes()
    if limit is not None and need > limit:
        raise TooLarge(f"{what} needs about {gib(need)} of memory (estimate) but only {gib(limit)} "
                       f"of {where} is free: ask for less")


def tree_bytes(tree) -> int:
    """Bytes of every array leaf of a pytree (or of its `jax.eval_shape`)."""
    return sum(int(x.size) * x.dtype.itemsize for x in jax.tree_util.tree_leaves(tree)
               if hasattr(x, "dtype"))
