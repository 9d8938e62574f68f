"""NavEnv under brax's own PPO trainer, as the README shows it, evaluation included."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers import training as brax_wrappers
from brax.training.agents.ppo import train as ppo

import mjxnav
from benchmarks.brax_compat import device_put_replicated_shim
from mjxnav.config import EnvConfig

CONFIG = EnvConfig(scenario="6x6", backend="rigid", episode_steps=40)


@pytest.fixture(scope="module")
def env():
    return mjxnav.NavEnv(CONFIG)


@pytest.mark.slow
def test_brax_ppo_trains_and_evaluates(env):
    """The README's lines at toy sizes: two training steps, evaluations before and after."""
    progress = []
    with device_put_replicated_shim():  # a no-op on the pinned jax; brax needs it on jax >= 0.10
        make_policy, params, metrics = ppo.train(
            environment=env, wrap_env_fn=mjxnav.brax_training_wrap,
            num_timesteps=2 * 16 * 8, episode_length=env.config.episode_steps, num_envs=16,
            unroll_length=8, batch_size=16, num_minibatches=1, num_updates_per_batch=1,
            num_evals=2, num_eval_envs=8, seed=0, progress_fn=lambda s, m: progress.append(m))
    assert len(progress) == 2 and metrics["eval/avg_episode_length"] == env.config.episode_steps
    final = progress[-1]
    assert final["eval/episode_episode/done"] == 1.0  # every first episode is counted once
    rates = [final[f"eval/episode_episode/{k}"] for k in ("success", "collision", "timeout")]
    assert np.isclose(sum(rates), 1.0)
    assert np.isfinite(final["eval/episode_reward"])
    policy = make_policy(params, deterministic=True)
    obs = jnp.zeros((3, env.observation_size))
    action, _ = policy(obs, jax.random.PRNGKey(0))
    assert action.shape == (3, 2)


def test_wrapper_keys_pass_through_step(env):
    """What brax's EpisodeWrapper scan and EvalWrapper need: keys a wrapper added to metrics and
    info come out of NavEnv.step (traced only: the structure is the point)."""
    state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    state.metrics["reward"] = state.reward
    state.info["wrapper_key"] = state.reward
    out = jax.eval_shape(env.step, state, jnp.zeros(2))
    assert jax.tree_util.tree_structure(out) == jax.tree_util.tree_structure(state)


def test_brax_default_wrapping_fails_loudly(env):
    wrapped = brax_wrappers.wrap(env, episode_length=env.config.episode_steps)
    state = jax.eval_shape(wrapped.reset, jax.random.split(jax.random.PRNGKey(0), 2))
    with pytest.raises(ValueError, match="brax_training_wrap"):
        jax.eval_shape(wrapped.step, state, jnp.zeros((2, 2)))


@pytest.mark.parametrize("kwargs", [{"episode_length": 800}, {"action_repeat": 2},
                                    {"randomization_fn": lambda sys: (sys, None)}])
def test_wrap_refuses_what_navenv_does_itself(env, kwargs):
    with pytest.raises(ValueError):
        mjxnav.brax_training_wrap(env, **{"episode_length": env.config.episode_steps, **kwargs})
