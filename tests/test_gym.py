"""The Gymnasium faces of NavEnv: Gymnasium's own checker, seeding, episode ends, the vector
env's same-step auto-reset, and the README's Stable-Baselines3 example."""

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from mjxnav.sim import arena
from mjxnav.config import EnvConfig  # noqa: E402
from mjxnav.deploy.gym import NavGymEnv, NavVectorEnv  # noqa: E402

CONFIG = EnvConfig(scenario="6x6", backend="rigid", episode_steps=20)


@pytest.mark.slow
def test_gymnasium_env_checker_passes():
    env = NavGymEnv(CONFIG, render_mode="rgb_array", renderer="matplotlib", render_size=96)
    check_env(env)  # spaces, reset seeding, step API, render
    assert env.observation_space == gymnasium.spaces.Box(-1.0, 1.0, (423,), np.float32)
    assert env.action_space == gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)


def test_seeding_and_episode_end():
    env = NavGymEnv(CONFIG, render_mode="rgb_array", renderer="matplotlib", render_size=96)
    first, _ = env.reset(seed=5)
    again, _ = env.reset(seed=5)
    other, _ = env.reset(seed=6)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)
    continued, _ = env.reset()  # no seed: the stream goes on, a new episode
    assert not np.array_equal(continued, other)
    table3, _ = env.reset(seed=0, options={"layout": arena.scenario("env1")})
    np.testing.assert_allclose(table3[:2], (np.array([2.0, 0.0]) - [-2.0, 0.0]) / 15.0, atol=1e-6)

    env.reset(seed=5)
    for step in range(1, CONFIG.episode_steps + 1):
        obs, reward, terminated, truncated, info = env.step(np.zeros(2, np.float32))
        assert env.observation_space.contains(obs) and np.isfinite(reward)
        if terminated or truncated:
            break
    assert truncated and not terminated and step == CONFIG.episode_steps  # hovering: a timeout
    assert info["is_success"] is False and info["episode_metrics"]["length"] == step
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape == (96, 96, 3) and frame.std() > 0


@pytest.mark.slow
def test_vector_env_steps_one_batch_and_resets_on_the_same_step():
    envs = NavVectorEnv(3, CONFIG)
    assert envs.observation_space.shape == (3, 423) and envs.action_space.shape == (3, 2)
    obs, _ = envs.reset(seed=1)
    np.testing.assert_array_equal(obs, envs.reset(seed=1)[0])
    assert len({row.tobytes() for row in obs}) == 3  # three different episodes
    for _ in range(CONFIG.episode_steps):
        obs, rewards, terminations, truncations, infos = envs.step(np.zeros((3, 2), np.float32))
        assert obs.shape == (3, 423) and rewards.shape == (3,) and envs.observation_space.contains(obs)
    assert truncations.all() and not terminations.any()
    assert infos["_final_obs"].all() and infos["final_obs"].shape == (3, 423)
    assert not np.allclose(infos["final_obs"], obs)  # obs already starts the next episodes
    assert np.all(obs[:, 421:] == 0)  # ... whose previous action is zero


@pytest.mark.slow
def test_stable_baselines3_ppo_runs_on_the_single_env():
    """The README's Stable-Baselines3 example, at toy sizes."""
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO

    env = NavGymEnv(CONFIG)
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=32, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=128)
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert env.action_space.contains(action.astype(np.float32))
