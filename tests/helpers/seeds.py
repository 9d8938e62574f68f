"""Fresh, replayable test seeds: `fresh_seed` (tests/conftest.py) and module fixtures use these."""

import os

import numpy as np
import pytest

SEED_VARIABLE = "MJXNAV_TEST_SEED"
"""Set it to replay one seed: `MJXNAV_TEST_SEED=123456 pytest "tests/test_x.py::test_y"`."""


def draw_seed() -> int:
    """A seed in [0, 2**31): drawn afresh, or `MJXNAV_TEST_SEED` when set."""
    fixed = os.environ.get(SEED_VARIABLE)
    if fixed is not None:
        try:
            return int(fixed)
        except ValueError:
            raise pytest.UsageError(f"{SEED_VARIABLE} must be a whole number (got {fixed!r})") from None
    return int(np.random.default_rng().integers(2**31))


def fresh_rng() -> tuple[np.random.Generator, int]:
    """A fresh NumPy generator and its seed, printed with the command that replays it: for
    module fixtures and helpers, which cannot take the function-scoped `fresh_seed` fixture."""
    seed = draw_seed()
    print(f"seed {seed}; replay with {SEED_VARIABLE}={seed}")
    return np.random.default_rng(seed), seed
