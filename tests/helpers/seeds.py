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
