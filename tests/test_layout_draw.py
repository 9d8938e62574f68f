"""`EnvConfig.layout_draw` (`mjxnav.task.autoreset`): "step" is the program before the option;
"rollout" starts ended episodes in the spare `NavEnv.refresh` drew, equal to direct sampling of
the keys it was given (fresh random keys), reuses it until the next refresh, flies continuing
episodes and evaluation exactly as "step", keeps the curriculum's replays at rate p, never
recompiles, and is refused or turned to "step" where nothing calls refresh."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxnav.config import (
    ConfigError,
    CurriculumConfig,
    EnvConfig,
    from_dict,
    preset,
    to_dict,
)
from mjxnav.deploy import brax_training, gym
from mjxnav.evaluation import trials
from mjxnav.learn.ppo import make_train
from mjxnav.runs import sweep
from mjxnav.sim import arena
from mjxnav.task import autoreset
from mjxnav.task.env import NavEnv

N = 8


def _config(draw: str, **fields) -> EnvConfig:
    """Episodes of one step, so that every step ends one and starts the next."""
    return EnvConfig(**{"scenario": "random", "backend": "rigid", "episode_steps": 1,
                        "layout_draw": draw, **fields})


def _leaves_equal(a, b) -> None:
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@functools.cache
def _programs(config: EnvConfig):
    """(env, jitted batched reset, step, refresh) of a config, compiled once per test run."""
    env = NavEnv(config)
    return (env, jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step)),
            jax.jit(jax.vmap(env.refresh)))


def _keys(seed: int, n: int = N) -> jax.Array:
    return jax.random.split(jax.random.PRNGKey(seed), n)


def test_the_field_validates_and_round_trips():
    assert EnvConfig().layout_draw == "step"
    with pytest.raises(ConfigError, match="env.layout_draw"):
        EnvConfig(layout_draw="episode")
    cfg = EnvConfig(layout_draw="rollout")
    assert from_dict(EnvConfig, to_dict(cfg)).layout_draw == "rollout"
    old = {k: v for k, v in to_dict(EnvConfig()).items() if k != "layout_draw"}
    assert from_dict(EnvConfig, old).layout_draw == "step"


def test_step_is_the_program_before_the_option(fresh_seed):
    """"step" holds no spare and no metric of its own, is the default's very program, and an
    ended episode starts in the layout of the step's own key (its rng's first split)."""
    base = EnvConfig(scenario="random", backend="rigid", episode_steps=1)
    envs = [NavEnv(base), NavEnv(dataclasses.replace(base, layout_draw="step"))]
    key, action = jax.random.PRNGKey(0), jnp.zeros(2)
    programs = [str(jax.make_jaxpr(lambda k, a, e=e: e.step(e.reset(k), a))(key, action))
                for e in envs]
    assert programs[0] == programs[1]
    env, reset, step, refresh = _programs(_config("step"))
    state = reset(_keys(fresh_seed))
    assert state.info["nav"].spare == () and autoreset.REUSED_METRIC not in state.metrics
    _leaves_equal(refresh(state, _keys(fresh_seed + 1)), state)
    drawn = jax.vmap(lambda k: env._sample_layout(jax.random.split(k, 5)[0]))(state.info["nav"].rng)
    after = step(state, jnp.zeros((N, 2)))
    assert np.all(np.asarray(after.done) == 1)
    _leaves_equal(after.info["nav"].layout, drawn)


def test_rollout_starts_episodes_in_the_refreshed_spare(fresh_seed):
    """After a refresh with fresh random keys, the episodes that end start in
    `arena.sampler(...)(key)` of those keys; a second end before the next refresh starts in the
    same spare again (marked); the same keys give the same states; nothing recompiles."""
    cfg = _config("rollout")
    env, reset, step, refresh = _programs(cfg)
    state = reset(_keys(fresh_seed))
    keys = _keys(fresh_seed + 1)
    state = refresh(state, keys)
    expected = jax.vmap(arena.sampler(cfg.scenario, cfg.arena))(keys)
    _leaves_equal(state.info["nav"].spare.layout, expected)
    actions = jnp.zeros((N, 2))
    first = step(state, actions)
    _leaves_equal(first.info["nav"].layout, expected)
    assert not np.asarray(first.metrics[autoreset.REUSED_METRIC]).any()
    second = step(first, actions)
    _leaves_equal(second.info["nav"].layout, expected)
    assert np.all(np.asarray(second.metrics[autoreset.REUSED_METRIC]) == 1)
    # A refresh with other keys: the next episodes fly those keys' layouts, unmarked.
    other = _keys(fresh_seed + 2)
    third = step(refresh(second, other), actions)
    _leaves_equal(third.info["nav"].layout, jax.vmap(env._sample_layout)(other))
    assert not np.asarray(third.metrics[autoreset.REUSED_METRIC]).any()
    # Same seed, same result; and every program compiled once.
    _leaves_equal(step(refresh(reset(_keys(fresh_seed)), keys), actions), first)
    assert step._cache_size() == 1 and refresh._cache_size() == 1 and reset._cache_size() == 1


@pytest.mark.slow  # end-to-end size: the slow tier (the fast one stays under 5 minutes)
def test_continuing_episodes_and_evaluation_fly_as_in_step(fresh_seed):
    """Until an episode ends, "rollout" is "step" exactly; evaluation (`run_trials`, the first
    episode of each `reset_to`) gives the same trials in both modes."""
    long = {"episode_steps": 40, "scenario": "6x6"}
    runs = {}
    for draw in ("step", "rollout"):
        env, reset, step, refresh = _programs(_config(draw, **long))
        state = refresh(reset(_keys(fresh_seed)), _keys(fresh_seed + 1))
        # Slow random commands: no episode ends in these 6 steps.
        actions = 0.2 * jax.random.uniform(jax.random.PRNGKey(fresh_seed), (6, N, 2), minval=-1)
        obs = []
        for a in actions:
            state = step(state, a)
            obs.append(state.obs)
        runs[draw] = (env, np.stack(obs))
    np.testing.assert_array_equal(runs["step"][1], runs["rollout"][1])

    @dataclasses.dataclass(frozen=True)
    class TowardGoal:
        def init(self, params, layouts, obs):
            return ()

        def act(self, params, carry, obs, info, key):
            return jnp.clip(obs[:, :2] * 4.0, -1.0, 1.0), carry

    layouts = trials.scenario_layouts("random", N, fresh_seed % 1000, runs["step"][0].config.arena)
    flown = {d: trials.run_trials(TowardGoal(), runs[d][0], layouts, seed=3) for d in runs}
    assert set(flown["step"].outcome) == set(flown["rollout"].outcome)
    for name, value in flown["step"].outcome.items():
        np.testing.assert_array_equal(np.asarray(value), np.asarray(flown["rollout"].outcome[name]))
    alive = np.asarray(flown["step"].alive)
    np.testing.assert_array_equal(np.asarray(flown["step"].position)[alive],
                                  np.asarray(flown["rollout"].position)[alive])


def test_failed_layouts_come_back_at_rate_p(fresh_seed):
    """With the curriculum on (p 0.4), every one-step episode fails (it times out away from the
    goal): the first episode's level enters the buffer on the step it ends, and the refresh
    after it picks that level again for about a share p of the environments."""
    p, n = 0.4, 1200
    cfg = _config("rollout", scenario="6x6",
                  curriculum=CurriculumConfig(replay_prob=p, buffer_size=4))
    env, reset, step, refresh = _programs(cfg)
    state = reset(_keys(fresh_seed, n))
    first_key = np.asarray(state.info["nav"].curriculum.key)
    actions = jnp.zeros((n, 2))
    state = step(state, actions)  # the first level is recorded; the reset's spare begins
    levels = state.info["nav"].curriculum
    assert np.all(np.asarray(levels.filled)[:, 0]) and np.all(np.asarray(levels.slot) == -1)
    state = step(refresh(state, _keys(fresh_seed + 1, n)), actions)
    levels = state.info["nav"].curriculum
    again = np.all(np.asarray(levels.key) == first_key, axis=1)
    assert abs(again.mean() - p) < 4 * np.sqrt(p * (1 - p) / n)
    np.testing.assert_array_equal(np.asarray(levels.slot), np.where(again, 0, -1))
    assert np.all(np.asarray(levels.keyed)) and np.all(np.asarray(levels.filled)[:, 1])
    _leaves_equal(state.info["nav"].layout, jax.vmap(env._sample_layout)(levels.key))
    # Ended again before a refresh: the same spare, flown unkeyed (it never enters the buffer).
    state = step(state, actions)
    levels = state.info["nav"].curriculum
    assert not np.asarray(levels.keyed).any() and np.all(np.asarray(levels.slot) == -1)


def test_paths_without_refresh_keep_step_or_refuse():
    rollout = _config("rollout", scenario="6x6")
    with pytest.raises(ValueError, match="env.layout_draw"):
        brax_training.wrap(NavEnv(rollout))
    assert not gym.NavGymEnv(rollout).env.draw.refreshes
    assert not gym.NavVectorEnv(2, rollout).env.draw.refreshes


def _tiny(draw: str):
    cfg = preset("tiny")
    env = dataclasses.replace(cfg.env, layout_draw=draw, episode_steps=8,
                              curriculum=CurriculumConfig(replay_prob=0.5, buffer_size=4))
    return dataclasses.replace(cfg, env=env, eval_trials=4)


class _Counting(NavEnv):
    """NavEnv that counts how often the learner traces `refresh`."""

    traced = 0

    def refresh(self, state, key):
        type(self).traced += 1
        return super().refresh(state, key)


def test_the_learner_refreshes_once_per_rollout():
    cfg = _tiny("rollout")
    trainer = make_train(cfg, _Counting(cfg.env))
    state = jax.eval_shape(trainer.init, jax.random.PRNGKey(0))
    jax.eval_shape(trainer.chunk, state)
    assert _Counting.traced == 1  # one rollout per iteration, in the chunk's scan


@pytest.mark.slow
def test_it_trains_tiny_deterministically_and_in_a_sweep():
    cfg = _tiny("rollout")
    runs = []
    for _ in range(2):
        trainer = make_train(cfg, NavEnv(cfg.env))
        state = trainer.init(jax.random.PRNGKey(0))
        for _ in range(2):
            state, metrics = trainer.train_chunk(state)
        assert trainer.train_chunk._cache_size() == 1
        runs.append((state.params, metrics))
    _leaves_equal(runs[0], runs[1])
    reused = np.asarray(runs[0][1][autoreset.REUSED_METRIC])
    assert np.all(np.isfinite(reused)) and np.all(reused <= 1)
    members = sweep.make_members([0, 1], {})
    result = sweep.run_sweep(cfg, members, log=None, final_eval=False)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(result.params))
    assert autoreset.REUSED_METRIC in result.curves["train"]
