"""What running brax 0.14.2's PPO on NavEnv takes: a `jax.device_put_replicated` for jax >= 0.10
(`device_put_replicated_shim`, which patches `jax` for the duration of a `with` block) and the
benchmark's env wrapping (`brax_wrap_env_fn`).

This lives with the benchmarks, outside the installed package, because it patches a
third-party library: mjxnav itself patches nothing (users of brax's trainer pass
`mjxnav.brax_training_wrap`; README.md says when they need the shim).
"""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Wrapper

BRAX_PMAP_AXIS = "i"
"""The axis name brax's ppo.train gives its pmap (brax/training/agents/ppo/train.py,
_PMAP_AXIS_NAME)."""


def replicate_to_devices(x, devices, axis_name: str = BRAX_PMAP_AXIS):
    """`jax.device_put_replicated` as jax < 0.10 had it: each leaf stacked along a new leading
    axis of len(devices), slice i on devices[i].

    The sharding's mesh axis is named like brax's pmap axis: then the replicated training state
    brax passes to its first epoch has the sharding of the state that epoch returns, and the
    second epoch does not compile again (with jax's own version, whose mesh axis is named
    "_device_put_replicated", it does; the data are the same either way)."""
    devices = list(devices)
    if not devices:
        raise ValueError("devices must be a non-empty sequence")
    mesh = jax.sharding.Mesh(np.array(devices), (axis_name,))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(axis_name))

    def one(leaf):
        leaf = jnp.asarray(leaf)
        return jax.device_put(jnp.broadcast_to(leaf[None], (len(devices), *leaf.shape)), sharding)

    return jax.tree.map(one, x)


@contextlib.contextmanager
def device_put_replicated_shim(force: bool = False):
    """Provide `jax.device_put_replicated` (removed in jax 0.10, still called by brax 0.14.2's
    ppo.train: brax issue 671) while inside, and remove it again on the way out. Yields whether
    the shim is in place. `force` installs it even where jax still has the original (tests)."""
    original = jax.__dict__.get("device_put_replicated")
    needed = force or not hasattr(jax, "device_put_replicated")
    if needed:
        jax.device_put_replicated = replicate_to_devices
    try:
        yield needed
    finally:
        if needed:
            if original is None:
                del jax.device_put_replicated
            else:
                jax.device_put_replicated = original


class BraxEpisodeInfo(Wrapper):
    """What brax's PPO rollout reads from an env besides obs, reward and done, for an env that
    resets itself: `info["episode_done"]` and `info["episode_metrics"]` ("sum_reward",
    "length"), filled from NavEnv's own `episode/*` metrics. Nothing is reset, truncated or
    replaced (brax's EpisodeWrapper and AutoResetWrapper would). It wraps a VmapWrapper and
    hides its two keys from the inner env, whose step rebuilds info from its own keys."""

    KEYS = ("episode_done", "episode_metrics")

    @staticmethod
    def _with(state, done, episode_return, length):
        info = dict(state.info)
        info["episode_done"] = done
        info["episode_metrics"] = {"sum_reward": episode_return, "length": length}
        return state.replace(info=info)

    def reset(self, rng):
        state = self.env.reset(rng)
        zeros = jnp.zeros_like(state.reward)
        return self._with(state, zeros, zeros, zeros)

    def step(self, state, action):
        inner = state.replace(info={k: v for k, v in state.info.items() if k not in self.KEYS})
        state = self.env.step(inner, action)
        m = state.metrics
        return self._with(state, state.done, m["episode/return"], m["episode/length"])


def brax_wrap_env_fn(env, episode_length=None, action_repeat=1, randomization_fn=None):
    """brax's `wrap_env_fn`: vmap only (brax's VmapWrapper) plus BraxEpisodeInfo; NavEnv
    resets itself, so neither EpisodeWrapper nor AutoResetWrapper is applied."""
    from brax.envs.wrappers.training import VmapWrapper

    if action_repeat != 1 or randomization_fn is not None:
        raise ValueError("the benchmark runs brax without action repeat or randomization")
    return BraxEpisodeInfo(VmapWrapper(env))
