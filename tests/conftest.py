"""Test session setup: one persistent XLA compilation cache for the session and its subprocesses.

Many tests build the same tiny environments and trainers; with the cache, a program compiled
once (in this process or a CLI subprocess) is reused instead of compiled again.
"""

import os
import tempfile

import jax
import pytest

_CACHE = os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", tempfile.mkdtemp(prefix="mjxnav-xla-cache-"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)


@pytest.fixture(scope="module")
def mj_model():
    """The vehicle's C MuJoCo model (assets/quadrotor.xml)."""
    from mjxnav import quadrotor  # after the cache setup above

    return quadrotor.load_model()


@pytest.fixture(scope="module")
def quads(mj_model):
    """A Quadrotor per physics backend, on the vehicle model."""
    from mjxnav import quadrotor
    from mjxnav.config import EnvConfig

    return {b: quadrotor.Quadrotor(mj_model, EnvConfig(backend=b)) for b in ("mjx", "rigid")}
