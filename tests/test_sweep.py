"""`mjxnav.sweep`: members vmapped in one program, per-member hyperparameters and reward weights,
the privileged critic, outputs and bad input (tiny preset, CPU)."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from mjxnav import sweep
from mjxnav.config import ConfigError, preset
from mjxnav.env import NavEnv
from mjxnav.ppo import Hyperparams, make_train

TINY = dataclasses.replace(preset("tiny"), eval_trials=4)


def _leaves(params, i=None):
    return [np.asarray(x if i is None else x[i]) for x in jax.tree.leaves(params)]


@pytest.fixture(scope="module")
def two_seeds():
    members = [sweep.Member(0), sweep.Member(1), sweep.Member(0)]
    return members, sweep.run_sweep(TINY, members, log=lambda m: None)


def test_seeds_differ_and_the_same_seed_repeats(two_seeds):
    members, result = two_seeds
    a, b, again = (_leaves(result.params, i) for i in range(3))
    assert any(not np.array_equal(x, y) for x, y in zip(a, b)), "seeds 0 and 1 trained the same"
    for x, y in zip(a, again):
        np.testing.assert_array_equal(x, y)
    assert result.timing["compilations_of_chunk"] == 1
    assert len(result.finals) == 3 and all(f["trials"] == 4 for f in result.finals)


def test_a_member_trains_what_the_plain_trainer_trains(two_seeds):
    """Member seed 1 against `make_train(...).train(PRNGKey(1))` of the same config."""
    _, result = two_seeds
    trainer = make_train(TINY, NavEnv(TINY.env))
    state, _ = jax.jit(trainer.train)(jax.random.PRNGKey(1))
    for x, y in zip(_leaves(result.params, 1), _leaves(state.params)):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5)


def test_set_values_reach_each_member():
    """A member with --set values trains what a config with those values trains."""
    members = sweep.make_members([3], {"ppo.learning_rate": [3e-3], "env.reward.k_obs": [-20.0],
                                       "ppo.clip_epsilon": [0.1]})
    assert [m.name for m in members] == ["learning_rate=0.003-k_obs=-20-clip_epsilon=0.1-seed3"]
    result = sweep.run_sweep(TINY, members, log=lambda m: None)
    cfg = sweep.member_config(TINY, members[0])
    assert cfg.ppo.learning_rate == 3e-3 and cfg.env.reward.k_obs == -20.0 and cfg.seed == 3
    trainer = make_train(cfg, NavEnv(cfg.env))
    state, _ = jax.jit(trainer.train)(jax.random.PRNGKey(3))
    for x, y in zip(_leaves(result.params, 0), _leaves(state.params)):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5)
    # ...and differs from the base config's run.
    base, _ = jax.jit(make_train(TINY, NavEnv(TINY.env)).train)(jax.random.PRNGKey(3))
    assert any(not np.allclose(x, y) for x, y in zip(_leaves(result.params, 0), _leaves(base.params)))


def test_hyperparams_reject_unknown_names():
    with pytest.raises(ConfigError, match="hyperparameters must be among"):
        Hyperparams.create(TINY.ppo, num_envs=3)


def test_privileged_critic_reads_the_layout_and_the_policy_loads(tmp_path):
    cfg = dataclasses.replace(TINY, ppo=dataclasses.replace(TINY.ppo, privileged_critic=True),
                              env=dataclasses.replace(TINY.env, reward=dataclasses.replace(
                                  TINY.env.reward, distance_mode="path")))
    env = NavEnv(cfg.env)
    trainer = make_train(cfg, env)
    assert trainer.networks.critic_input_size == 423 + env.privileged_size
    state, metrics = jax.jit(trainer.train)(jax.random.PRNGKey(0))
    assert float(np.max(metrics["nan"])) == 0.0
    kernel = state.params.critic["params"]["MLP_0"]["Dense_0"]["kernel"]
    assert kernel.shape[0] == 430
    # The privileged features are in range and describe the state obs describes.
    s = env.reset(jax.random.PRNGKey(5))
    assert s.info["privileged"].shape == (7,)
    assert np.all(np.abs(np.asarray(s.info["privileged"])) <= 1.0)
    assert float(s.info["privileged"][-1]) == 1.0  # the whole episode left
    from mjxnav import checkpoint
    checkpoint.save_policy(tmp_path / "p", state.params, cfg, {})
    policy = checkpoint.load_policy(tmp_path / "p")
    assert policy.networks.critic_input_size == 430


def test_cli_writes_results_and_rejects_bad_input(tmp_path, capsys):
    out = tmp_path / "sw"
    assert sweep.main(["--preset", "tiny", "--seeds", "1", "--set", "ppo.entropy_coef=0,0.01",
                       "--eval-trials", "4", "--out", str(out)]) == 0
    doc = json.loads((out / "results.json").read_text())
    assert set(doc["settings"]) == {"entropy_coef=0", "entropy_coef=0.01"}
    assert len(doc["members"]) == 2
    curves = json.loads((out / "curves.json").read_text())
    assert len(curves["eval"]["success"][-1]) == 2
    assert (out / "curves.png").stat().st_size > 1000
    assert (out / "members" / "entropy_coef=0.01-seed1" / "policy.npz").is_file()
    for bad, match in ((["--set", "ppo.num_envs=1,2"], "--set must be"),
                       (["--set", "ppo.gamma=nan"], "distinct finite"),
                       (["--seeds", "0,0"], "--seeds"),
                       (["--set", "ppo.gamma=2"], "ppo.gamma"),
                       (["--out", str(out)], "already holds")):
        capsys.readouterr()
        assert sweep.main(["--preset", "tiny", *bad]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error:") and match in err and "\n" not in err, err
