"""Exit statuses and the user-error type shared by the command lines."""

from __future__ import annotations

import signal

EXIT_USAGE = 2
EXIT_NAN = 3


class UsageError(ValueError):
    """A mistake in what the user asked for; reported as one line."""


EXIT_STOPPED = 128 + signal.SIGTERM
"""Status of a sweep that SIGTERM stopped at a chunk boundary (what a shell reports for a
process SIGTERM ended)."""


SEED_LIMIT = 2**31
"""Seeds are JAX PRNG seeds held in int32: [0, 2**31), as `TrainConfig.seed` checks."""


def check_seed(seed: int, option: str = "--seed") -> int:
    """`seed`, or a one-line UsageError unless it is a whole number in [0, 2**31)."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < SEED_LIMIT:
        raise UsageError(f"{option} must be in [0, 2**31) (got {seed!r})")
    return seed


def check_count(value: int, option: str, low: int = 1, high: int = SEED_LIMIT - 1) -> int:
    """`value`, or a one-line UsageError unless it is a whole number in [low, high]."""
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise UsageError(f"{option} must be a whole number in [{low}, {high}] (got {value!r})")
    return value
