"""Test session setup: one persistent XLA compilation cache, and replayable fresh seeds.

Many tests build the same tiny environments and trainers; with the cache, a program compiled
once (in this process, a worker beside it, a CLI subprocess or an earlier run of the suite) is
reused instead of compiled again. The cache lives in a stable folder that survives between runs:
`MJXNAV_TEST_CACHE`, else `~/.cache/mjxnav/xla-tests`. XLA keys every entry by the program,
the jax version and the machine, so a stale entry is never used.

Parity tests draw fresh random inputs on every run through the `fresh_seed` fixture. A failing
test prints the seed it drew and the command that replays it:

    MJXNAV_TEST_SEED=123456 pytest "tests/test_lidar.py::test_parity_with_mj_ray"
"""

import os
from pathlib import Path

import jax
import pytest

from helpers.seeds import SEED_VARIABLE, draw_seed

_CACHE = os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.environ.get(
    "MJXNAV_TEST_CACHE", str(Path.home() / ".cache" / "mjxnav" / "xla-tests")))
Path(_CACHE).mkdir(parents=True, exist_ok=True)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)


@pytest.fixture(scope="module")
def mj_model():
    """The vehicle's C MuJoCo model (assets/quadrotor.xml)."""
    from mjxnav.sim import quadrotor  # after the cache setup above

    return quadrotor.load_model()


@pytest.fixture(scope="module")
def quads(mj_model):
    """A Quadrotor per physics backend, on the vehicle model."""
    from mjxnav.sim import quadrotor
    from mjxnav.config import EnvConfig

    return {b: quadrotor.Quadrotor(mj_model, EnvConfig(backend=b)) for b in ("mjx", "rigid")}


@pytest.fixture
def fresh_seed(request):
    """A seed in [0, 2**31): drawn afresh for each test, or `MJXNAV_TEST_SEED` when set."""
    seed = draw_seed()
    request.node.user_properties.append(("fresh_seed", seed))
    return seed


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    seeds = [v for k, v in item.user_properties if k == "fresh_seed"]
    if report.failed and seeds:
        report.sections.append(("fresh seed", f"this test drew seed {seeds[0]}; replay it with\n"
                                f"    {SEED_VARIABLE}={seeds[0]} pytest \"{item.nodeid}\""))
