"""mjxnav.learn.rollout: the one rollout primitive against a plain Python loop of env.step."""

import pytest
import functools

import jax
import jax.numpy as jnp
import numpy as np

from mjxnav.learn import rollout
from mjxnav.config import EnvConfig
from mjxnav.task.env import NavEnv

B, T = 3, 9


@functools.lru_cache(maxsize=None)
def tiny_env():
    # Episodes of 4 steps: within 9 steps every environment ends (and restarts) its first one.
    return NavEnv(EnvConfig(scenario="6x6", backend="rigid", episode_steps=4))


def random_action(state, key):
    return jax.random.uniform(key, state.obs.shape[:-1] + (2,), minval=-1.0, maxval=1.0)


def counting_policy(state, key, carry):
    """Random actions; the carry counts the steps; the extras are the step index."""
    return random_action(state, key), carry + 1, carry


@functools.lru_cache(maxsize=None)
def unroll_fn():
    env = tiny_env()

    def run(state, key):
        def record(step):
            return {"obs": step.state.obs, "next_obs": step.next_state.obs,
                    "reward": step.next_state.reward, "done": step.next_state.done,
                    "action": step.action, "extras": step.extras, "alive": step.alive,
                    "first_end": step.first_end}

        def first_length(acc, step):  # the first episode's length, from the fold
            return acc + step.alive.astype(jnp.int32)

        return rollout.rollout(jax.vmap(env.step), counting_policy, state, key, T,
                               carry=jnp.int32(0), record=record,
                               fold=(jnp.zeros((B,), jnp.int32), first_length))

    return jax.jit(run)


@pytest.mark.slow
def test_rollout_matches_a_python_loop_of_env_step():
    env = tiny_env()
    state0 = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(4), B))
    key = jax.random.PRNGKey(11)
    unroll = unroll_fn()(state0, key)

    step = jax.jit(jax.vmap(env.step))
    state, ended = state0, np.zeros(B, bool)
    rows = []
    for t, k in enumerate(jax.random.split(key, T)):
        action = random_action(state, k)
        nxt = step(state, action)
        done = np.asarray(nxt.done) > 0
        rows.append({"obs": state.obs, "action": action, "next_obs": nxt.obs, "reward": nxt.reward,
                     "done": nxt.done, "alive": ~ended, "first_end": done & ~ended, "extras": t})
        ended = ended | done
        state = nxt

    records = jax.device_get(unroll.records)
    for name in ("obs", "action", "next_obs", "reward", "done", "alive", "first_end", "extras"):
        expected = np.stack([np.asarray(r[name]) for r in rows])
        np.testing.assert_allclose(records[name], expected, rtol=1e-6, atol=1e-6, err_msg=name)
    np.testing.assert_allclose(unroll.state.obs, state.obs, rtol=1e-6, atol=1e-6)
    assert int(unroll.carry) == T
    np.testing.assert_array_equal(unroll.ended, ended)
    assert ended.all()
    # The fold's count of alive steps is the first episode's length: 4 steps, or fewer on a collision.
    lengths = records["first_end"].argmax(axis=0) + 1
    np.testing.assert_array_equal(unroll.fold, lengths)
    assert np.all((lengths >= 1) & (lengths <= 4))

    # Fresh key, same shapes: no second compilation.
    unroll_fn()(state0, jax.random.PRNGKey(12))
    assert unroll_fn()._cache_size() == 1


@pytest.mark.slow
def test_one_environment_without_keys_or_recorder():
    """Unbatched (env.step, as render flies), key None (the policy gets None), no recorder: the
    final state is the loop's."""
    env = tiny_env()
    state0 = env.reset(jax.random.PRNGKey(2))

    def policy(state, key, carry):
        assert key is None
        return jnp.array([0.6, -0.3]), carry, None

    unroll = jax.jit(lambda s: rollout.rollout(env.step, policy, s, None, 3))(state0)
    assert unroll.records is None and unroll.fold is None and unroll.ended.shape == ()
    state = state0
    for _ in range(3):
        state = jax.jit(env.step)(state, jnp.array([0.6, -0.3]))
    np.testing.assert_allclose(unroll.state.obs, state.obs, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(unroll.state.info["nav"].final_position, state.info["nav"].final_position,
                               rtol=1e-6, atol=1e-6)
