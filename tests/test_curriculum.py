"""The layout curriculum (`mjxnav.task.curriculum`, `EnvConfig.curriculum`): prioritized level
replay's priorities against a hand computation on fresh random scores, its sampling frequencies,
the buffer's updates, and the environment: replays fly the buffered key's layout, off (or at
replay_prob 0) changes nothing, evaluation's `reset_to` is unaffected, and a tiny training run.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers.seeds import fresh_rng

from mjxnav.cli.sweep import parse_set
from mjxnav.cli.train import parse_config_options
from mjxnav.config import ConfigError, CurriculumConfig, EnvConfig, preset
from mjxnav.errors import UsageError
from mjxnav.learn.ppo import make_train
from mjxnav.runs import sweep
from mjxnav.task import curriculum
from mjxnav.task.env import NavEnv

K = 6


def random_levels(rng, config, num_filled):
    """A buffer of K slots, `num_filled` of them (at random places) filled with fresh random
    scores, keys and staleness."""
    filled = np.zeros(K, bool)
    filled[rng.choice(K, num_filled, replace=False)] = True
    episodes = 50
    return curriculum.Levels(
        keys=jnp.asarray(rng.integers(0, 2**32, (K, 2), dtype=np.uint32)),
        scores=jnp.asarray(np.where(filled, rng.random(K), 0.0), jnp.float32),
        last_drawn=jnp.asarray(np.where(filled, rng.integers(0, episodes, K), 0), jnp.int32),
        filled=jnp.asarray(filled), episodes=jnp.int32(episodes),
        key=jnp.asarray(rng.integers(0, 2**32, 2, dtype=np.uint32)), slot=jnp.int32(-1),
        keyed=jnp.bool_(True), replay_prob=jnp.float32(config.replay_prob))


def reference_distribution(levels, temperature, rho):
    """PLR's P_replay (Jiang et al. 2021, Eqs. 1-2) in plain Python."""
    scores, filled = np.asarray(levels.scores), np.asarray(levels.filled)
    slots = [i for i in range(K) if filled[i]]
    by_score = sorted(slots, key=lambda i: (-scores[i], i))
    h = {i: 1.0 / (by_score.index(i) + 1) for i in slots}
    total_h = sum(v ** (1 / temperature) for v in h.values())
    age = {i: int(levels.episodes) - int(levels.last_drawn[i]) for i in slots}
    total_age = sum(age.values())
    p = np.zeros(K)
    for i in slots:
        p[i] = (1 - rho) * h[i] ** (1 / temperature) / total_h + rho * age[i] / total_age
    return p


@pytest.mark.parametrize("temperature,rho", [(0.1, 0.1), (1.0, 0.0), (0.3, 0.5), (5.0, 1.0)])
def test_replay_distribution_matches_a_hand_computation(fresh_seed, temperature, rho):
    rng = np.random.default_rng(fresh_seed)
    config = CurriculumConfig(replay_prob=0.5, buffer_size=K, temperature=temperature,
                              staleness_weight=rho)
    for num_filled in (1, 3, K):
        levels = random_levels(rng, config, num_filled)
        p = np.asarray(curriculum.replay_distribution(config, levels))
        np.testing.assert_allclose(p, reference_distribution(levels, temperature, rho),
                                   rtol=1e-5, atol=1e-7)
        assert np.all(p[~np.asarray(levels.filled)] == 0) and abs(p.sum() - 1) < 1e-5
    # Rank weights alone: 1 / rank ** (1 / beta), ties ranked by slot; nothing when empty.
    w = curriculum.rank_weights(jnp.array([0.2, 0.9, 0.2, 0.5]), jnp.ones(4, bool), 0.5)
    np.testing.assert_allclose(w, np.array([1 / 9, 1, 1 / 16, 1 / 4]) / (1 + 1 / 4 + 1 / 9 + 1 / 16),
                               rtol=1e-6)
    assert not np.asarray(curriculum.rank_weights(jnp.ones(3), jnp.zeros(3, bool), 0.1)).any()
    # Staleness with every level drawn just now: uniform over the filled slots.
    np.testing.assert_allclose(curriculum.staleness_weights(
        jnp.array([7, 7, 0]), jnp.array([True, True, False]), jnp.int32(7)), [0.5, 0.5, 0.0])


def test_draws_follow_the_priorities_and_only_filled_slots(fresh_seed):
    rng = np.random.default_rng(fresh_seed)
    config = CurriculumConfig(replay_prob=0.3, buffer_size=K, temperature=0.5,
                              staleness_weight=0.3)
    levels = random_levels(rng, config, 4)
    n = 40_000
    keys = jax.random.split(jax.random.PRNGKey(fresh_seed), n)
    fresh = jnp.zeros(2, jnp.uint32)
    drawn = jax.jit(jax.vmap(lambda k: curriculum.draw(config, levels, k, fresh)))(keys)
    replayed = np.asarray(drawn.slot) >= 0
    # The replay coin: p, within 4 standard errors.
    assert abs(replayed.mean() - 0.3) < 4 * np.sqrt(0.3 * 0.7 / n)
    slots = np.asarray(drawn.slot)[replayed]
    freq = np.bincount(slots, minlength=K) / len(slots)
    p = np.asarray(curriculum.replay_distribution(config, levels))
    assert np.all(freq[~np.asarray(levels.filled)] == 0)
    np.testing.assert_allclose(freq, p, atol=4 * np.sqrt(p * (1 - p) / len(slots)).max() + 1e-3)
    # A replay runs the buffered key (and marks it drawn now); a fresh draw runs the fresh key.
    np.testing.assert_array_equal(np.asarray(drawn.key)[replayed],
                                  np.asarray(levels.keys)[slots])
    assert not np.asarray(drawn.key)[~replayed].any()
    assert np.all(np.asarray(drawn.last_drawn)[replayed, slots] == 51)
    # With nothing buffered, nothing is replayed, whatever p.
    empty = curriculum.empty(dataclasses.replace(config, replay_prob=1.0), fresh, True)
    assert np.all(np.asarray(jax.vmap(lambda k: curriculum.draw(config, empty, k, fresh))(
        keys[:100]).slot) == -1)


def test_the_buffer_keeps_failures_and_updates_replayed_scores():
    config = CurriculumConfig(replay_prob=0.5, buffer_size=2, score_ema=0.5)
    def key(i):
        return jnp.array([0, i], jnp.uint32)

    levels = curriculum.empty(config, key(1), True)
    levels = curriculum.record(config, levels, 0.0)  # a success enters an empty slot
    levels = curriculum.record(config, levels.replace(key=key(2)), 1.0)
    np.testing.assert_array_equal(levels.filled, [True, True])
    np.testing.assert_array_equal(levels.scores, [0.0, 1.0])
    full = levels.replace(key=key(3), episodes=jnp.int32(5))
    # A full buffer: a fresh success stays out of one whose lowest score is above 0; a fresh
    # failure replaces the lowest score.
    above = full.replace(scores=jnp.array([0.5, 1.0]))
    np.testing.assert_array_equal(curriculum.record(config, above, 0.0).keys, above.keys)
    failed = curriculum.record(config, full, 1.0)
    np.testing.assert_array_equal(failed.keys[0], key(3))
    assert failed.scores[0] == 1.0 and failed.last_drawn[0] == 5
    # A replayed level's score moves toward its newest episode's.
    replayed = curriculum.record(config, failed.replace(slot=jnp.int32(1)), 0.0)
    np.testing.assert_array_equal(replayed.scores, [1.0, 0.5])
    np.testing.assert_array_equal(replayed.keys, failed.keys)
    # Ties in score (both 1): a new failure still enters, in place of the stalest.
    for stale in (0, 1):
        last = jnp.array([5, 5]).at[stale].set(2)
        tied = curriculum.record(config, failed.replace(last_drawn=last, key=key(4)), 1.0)
        np.testing.assert_array_equal(tied.keys[stale], key(4))
        np.testing.assert_array_equal(tied.keys[1 - stale], failed.keys[1 - stale])
    # An episode in a given layout (reset_to, not a key's) never enters.
    foreign = curriculum.record(config, curriculum.empty(config, key(9), False), 1.0)
    assert not np.asarray(foreign.filled).any()


def test_a_failed_layout_returns_with_the_configured_probability(fresh_seed):
    config = CurriculumConfig(replay_prob=0.4, buffer_size=4)
    stage = curriculum.stage(config)
    levels = stage.start(jnp.array([0, 77], jnp.uint32), True)
    n = 20_000
    fresh = jax.random.split(jax.random.PRNGKey(fresh_seed), n)
    # The first episode fails and ends: the next reset flies its layout again with p 0.4.
    after, key = jax.vmap(lambda k: stage.next_key(levels, k, jnp.bool_(True), jnp.bool_(False)))(fresh)
    again = np.all(np.asarray(key) == np.array([0, 77]), axis=1)
    assert abs(again.mean() - 0.4) < 4 * np.sqrt(0.4 * 0.6 / n)
    assert np.all(np.asarray(after.slot)[again] == 0) and np.all(np.asarray(after.slot)[~again] == -1)
    np.testing.assert_array_equal(np.asarray(key)[~again], np.asarray(fresh)[~again])
    # An episode still running keeps its level and the buffer.
    kept, key = stage.next_key(levels, fresh[0], jnp.bool_(False), jnp.bool_(False))
    np.testing.assert_array_equal(key, [0, 77])
    assert not np.asarray(kept.filled).any()


# ------------------------------------------------------------------------------ the environment

STEPS = 24
NUM_ENVS = 16


def _env(replay_prob=0.0, **curriculum_fields):
    return NavEnv(EnvConfig(scenario="6x6", backend="rigid", episode_steps=2, curriculum=(
        CurriculumConfig(replay_prob=replay_prob, buffer_size=4, **curriculum_fields))))


def _flight(env, state):
    """STEPS steps of NUM_ENVS environments under a fixed command: per step the state's nav, obs
    and metrics."""
    def body(s, _):
        s = jax.vmap(env.step)(s, jnp.full((NUM_ENVS, 2), 0.3))
        return s, (s.info["nav"], s.obs, s.metrics)
    return jax.lax.scan(body, state, None, STEPS)[1]


@pytest.fixture(scope="module")
def flights():
    """name -> (env, start, jitted flight, flight) of the curriculum off and on at replay_prob
    0.5, and on with p 0 and 1 set in its state (as in sweep members), all from the same keys:
    two compiled programs."""
    rng, _ = fresh_rng()
    keys = jax.random.split(jax.random.PRNGKey(int(rng.integers(2**31))), NUM_ENVS)
    builds = {}
    out = {}
    for name, built_p, state_p in (("off", 0.0, None), ("zero", 0.5, 0.0), ("one", 0.5, 1.0),
                                   ("half", 0.5, None)):
        if built_p not in builds:
            env = _env(built_p)
            builds[built_p] = (env, jax.jit(lambda s, env=env: _flight(env, s)))
        env, fly = builds[built_p]
        start = jax.vmap(env.reset)(keys)
        if state_p is not None:
            nav = start.info["nav"]
            nav = nav.replace(curriculum=nav.curriculum.replace(
                replay_prob=jnp.full(NUM_ENVS, state_p, jnp.float32)))
            start = start.replace(info={**start.info, "nav": nav})
        out[name] = (env, start, fly, fly(start))
    return out


def test_off_is_the_program_before_the_curriculum():
    """Off, whatever its other fields: no curriculum state, no metrics of its own, and the very
    program of the default config."""
    off = EnvConfig(scenario="6x6", backend="rigid",
                    curriculum=CurriculumConfig(buffer_size=3, temperature=2.0, score_ema=0.1))
    assert not off.curriculum.enabled and not EnvConfig().curriculum.enabled
    envs = [NavEnv(EnvConfig(scenario="6x6", backend="rigid")), NavEnv(off)]
    key, action = jax.random.PRNGKey(0), jnp.zeros(2)
    programs = [str(jax.make_jaxpr(lambda k, a, e=e: e.step(e.reset(k), a))(key, action))
                for e in envs]
    assert programs[0] == programs[1]
    state = jax.eval_shape(envs[1].reset, key)
    assert state.info["nav"].curriculum == ()
    assert not any(k.startswith("curriculum/") for k in state.metrics)


def test_replay_prob_zero_flies_exactly_what_off_flies(flights):
    off, zero = flights["off"][3], flights["zero"][3]
    np.testing.assert_array_equal(off[1], zero[1])
    for a, b in zip(jax.tree.leaves(off[0].layout), jax.tree.leaves(zero[0].layout)):
        np.testing.assert_array_equal(a, b)
    assert not np.asarray(zero[2]["curriculum/replay_fraction"]).any()


def test_replays_fly_the_buffered_keys_layout(flights):
    env, start, _, (nav, _, metrics) = flights["half"]
    levels = nav.curriculum
    # Every running episode's layout is its key's, replayed or fresh.
    drawn = jax.vmap(jax.vmap(env._sample_layout))(levels.key)
    for a, b in zip(jax.tree.leaves(drawn), jax.tree.leaves(nav.layout)):
        np.testing.assert_array_equal(a, b)
    replayed = np.asarray(levels.slot) >= 0
    slot_keys = np.take_along_axis(np.asarray(levels.keys),
                                   np.maximum(np.asarray(levels.slot), 0)[..., None, None], axis=2)
    np.testing.assert_array_equal(np.asarray(levels.key)[replayed], slot_keys[..., 0, :][replayed])
    # Every episode (2 steps) fails: after the first, half the resets replay.
    resets = np.asarray(metrics["episode/done"]) > 0
    assert abs(replayed[resets].mean() - 0.5) < 0.15
    assert np.asarray(metrics["curriculum/mean_score"])[-1].min() == 1.0
    # With p 1, every episode flies its environment's first layout again.
    _, start, _, (nav, _, _) = flights["one"]
    for a, b in zip(jax.tree.leaves(nav.layout), jax.tree.leaves(start.info["nav"].layout)):
        np.testing.assert_array_equal(a, np.broadcast_to(b, a.shape))


def test_evaluation_layouts_are_unaffected_and_nothing_recompiles(flights):
    """`reset_to` (held-out layouts) flies the same first episode with the curriculum on, and a
    second flight of other states reuses the compiled program."""
    layouts = jax.vmap(flights["off"][0]._sample_layout)(
        jax.random.split(jax.random.PRNGKey(7), NUM_ENVS))
    keys = jax.random.split(jax.random.PRNGKey(8), NUM_ENVS)
    runs = {}
    for name in ("off", "one"):
        env, _, fly, _ = flights[name]
        runs[name] = fly(jax.vmap(env.reset_to)(layouts, keys))
        assert fly._cache_size() == 1
    # The first episode (2 steps) agrees; its end never enters the buffer.
    np.testing.assert_array_equal(runs["off"][1][:1], runs["one"][1][:1])
    assert not np.asarray(runs["one"][0].curriculum.filled[1]).any()


def test_the_cli_and_sweep_reach_it():
    cfg = parse_config_options(preset("tiny"), ["--env.curriculum.replay-prob", "0.5",
                                                "--env.curriculum.buffer-size", "4"])
    assert cfg.env.curriculum == CurriculumConfig(replay_prob=0.5, buffer_size=4)
    with pytest.raises((UsageError, ConfigError), match="env.curriculum.replay_prob"):
        parse_config_options(preset("tiny"), ["--env.curriculum.replay-prob", "2"])
    assert parse_set("env.curriculum.replay_prob=0,0.5") == ("env.curriculum.replay_prob", [0.0, 0.5])
    members = sweep.make_members([0], {"env.curriculum.replay_prob": [0.0, 0.5]})
    assert sweep.sweep_env_config(preset("tiny"), members).curriculum.replay_prob == 0.5
    assert not sweep.sweep_env_config(preset("tiny"), [sweep.Member(0)]).curriculum.enabled
    _, weights = sweep.member_hyper(preset("tiny"), members)
    np.testing.assert_array_equal(weights["replay_prob"], [0.0, 0.5])


@pytest.mark.slow
def test_it_trains_tiny():
    cfg = parse_config_options(preset("tiny"), ["--env.curriculum.replay-prob", "0.5",
                                                "--env.curriculum.buffer-size", "4",
                                                "--env.episode-steps", "16"])
    trainer = make_train(cfg, NavEnv(cfg.env))
    state, metrics = jax.jit(trainer.train)(jax.random.PRNGKey(0))
    for name in curriculum.METRICS:
        assert np.all(np.isfinite(np.asarray(metrics[name])))
    assert np.asarray(metrics["curriculum/filled"]).max() > 0
    assert np.asarray(metrics["curriculum/replay_fraction"]).max() > 0
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(state.params))


@pytest.mark.slow
def test_a_sweep_member_at_zero_trains_what_the_curriculum_off_trains():
    """`--set env.curriculum.replay_prob=0,0.5`: the member at 0 trains what a plain run with
    the curriculum off trains, and the curriculum figures are curves."""
    tiny = preset("tiny")  # with episodes short enough to end, and so to be replayed
    tiny = dataclasses.replace(tiny, eval_trials=4,
                               env=dataclasses.replace(tiny.env, episode_steps=16))
    members = sweep.make_members([0], {"env.curriculum.replay_prob": [0.0, 0.5]})
    result = sweep.run_sweep(tiny, members, log=None, final_eval=False)
    state, _ = jax.jit(make_train(tiny, NavEnv(tiny.env)).train)(jax.random.PRNGKey(0))
    for x, y in zip(jax.tree.leaves(result.params), jax.tree.leaves(state.params)):
        np.testing.assert_allclose(np.asarray(x)[0], y, rtol=1e-4, atol=1e-5)
    assert result.curves["train"]["curriculum/replay_fraction"][-1][0] == 0
    assert result.curves["train"]["curriculum/replay_fraction"][-1][1] > 0
