"""`mjxnav.sweep`: members vmapped in one program, per-member hyperparameters and reward weights,
the privileged critic, outputs, a sweep stopped by SIGTERM and resumed, and bad input (tiny
preset, CPU)."""

import contextlib
import dataclasses
import io
import json
import os
import signal

import jax
import numpy as np
import pytest

from mjxnav.learn import checkpoint as ckpt
from mjxnav.learn import loop
from mjxnav import errors
from mjxnav.cli import sweep as sweep_cli
from mjxnav.runs import sweep
from mjxnav.config import ConfigError, preset
from mjxnav.task.env import NavEnv
from mjxnav.learn.ppo import Hyperparams, make_train

TINY = dataclasses.replace(preset("tiny"), eval_trials=4)


def _leaves(params, i=None):
    return [np.asarray(x if i is None else x[i]) for x in jax.tree.leaves(params)]


@pytest.fixture(scope="module")
def two_seeds():
    members = [sweep.Member(0), sweep.Member(1), sweep.Member(0)]
    return members, sweep.run_sweep(TINY, members, log=lambda m: None)


@pytest.mark.slow
def test_seeds_differ_and_the_same_seed_repeats(two_seeds):
    """Seeds 0 and 1 train apart; seed 0 in the first and in the last member trains the same up
    to rounding. Not bit for bit: XLA:CPU may vectorize across the member axis and run the
    last lane through other code (seen on an AMD EPYC VM: 3e-8 apart after the tiny run; the
    same sweep run twice, or resumed, repeats bit for bit, test_a_resumed_sweep_...)."""
    members, result = two_seeds
    a, b, again = (_leaves(result.params, i) for i in range(3))
    assert any(not np.allclose(x, y, rtol=1e-3, atol=1e-4) for x, y in zip(a, b)), (
        "seeds 0 and 1 trained the same")
    for x, y in zip(a, again):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-6)
    assert result.timing["compilations_of_chunk"] == 1
    assert len(result.finals) == 3 and all(f["trials"] == 4 for f in result.finals)


@pytest.mark.slow
def test_a_member_trains_what_the_plain_trainer_trains(two_seeds):
    """Member seed 1 against `make_train(...).train(PRNGKey(1))` of the same config."""
    _, result = two_seeds
    trainer = make_train(TINY, NavEnv(TINY.env))
    state, _ = jax.jit(trainer.train)(jax.random.PRNGKey(1))
    for x, y in zip(_leaves(result.params, 1), _leaves(state.params)):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5)


@pytest.mark.slow
def test_set_values_reach_each_member():
    """A member with --set values trains what a config with those values trains."""
    members = sweep.make_members([3], {"ppo.learning_rate": [3e-3], "env.reward.k_obs": [-20.0],
                                       "ppo.clip_epsilon": [0.1], "env.reward.speed_max_mps": [0.5]})
    assert [m.name for m in members] == [
        "learning_rate=0.003-k_obs=-20-clip_epsilon=0.1-speed_max_mps=0.5-seed3"]
    result = sweep.run_sweep(TINY, members, log=lambda m: None)
    cfg = sweep.member_config(TINY, members[0])
    assert cfg.ppo.learning_rate == 3e-3 and cfg.env.reward.k_obs == -20.0 and cfg.seed == 3
    assert cfg.env.reward.speed_max_mps == 0.5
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


@pytest.mark.slow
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
    from mjxnav.learn import checkpoint
    checkpoint.save_policy(tmp_path / "p", state.params, cfg, {})
    policy = checkpoint.load_policy(tmp_path / "p")
    assert policy.networks.critic_input_size == 430


CLI = ["--preset", "tiny", "--seeds", "1", "--set", "ppo.entropy_coef=0,0.01", "--eval-trials", "4",
       "--ppo.total-timesteps", str(16 * 16 * 8), "--eval-every-chunks", "1",
       "--checkpoint-every-chunks", "3"]
"""Two members, 4 chunks of 2 iterations: evaluated after each, checkpointed after the third and
the last."""
NAMES = ["entropy_coef=0-seed1", "entropy_coef=0.01-seed1"]


@pytest.fixture(scope="module")
def cli_sweep(tmp_path_factory):
    """The folder of `python -m mjxnav.sweep CLI` run to its end."""
    out = tmp_path_factory.mktemp("sweep") / "whole"
    assert sweep_cli.main([*CLI, "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def stopped_sweep(tmp_path_factory):
    """The same sweep sent SIGTERM during its second chunk, as `timeout` would: its folder, and
    what it held just before that chunk and once the sweep returned."""
    out = tmp_path_factory.mktemp("sweep") / "stopped"
    seen = {}
    run_chunks = loop.run_chunks

    def run_chunks_with_sigterm(chunk_fn, state, schedule, hooks, clock=None):
        calls = []

        def chunk(state):
            calls.append(None)
            if len(calls) == 2:
                seen["curves_before"] = json.loads((out / "curves.json").read_text())
                seen["checkpoints_before"] = ckpt.list_checkpoints(out)
                os.kill(os.getpid(), signal.SIGTERM)
            return chunk_fn(state)

        return run_chunks(chunk, state, schedule, hooks, clock)

    err = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stderr(err):
        mp.setattr(loop, "run_chunks", run_chunks_with_sigterm)
        seen["code"] = sweep_cli.main([*CLI, "--out", str(out)])
    seen["stderr"] = err.getvalue()
    seen["files"] = sorted(str(p.relative_to(out)) for p in out.rglob("*"))
    seen["curves_after"] = json.loads((out / "curves.json").read_text())
    return out, seen


@pytest.mark.slow
def test_cli_writes_results_and_rejects_bad_input(cli_sweep, capsys):
    out = cli_sweep
    doc = json.loads((out / "results.json").read_text())
    assert set(doc["settings"]) == {"entropy_coef=0", "entropy_coef=0.01"}
    assert len(doc["members"]) == 2 and doc["timing"]["segments"] == 1
    curves = json.loads((out / "curves.json").read_text())
    assert curves["members"] == NAMES and len(curves["eval"]["success"]) == 4
    assert len(curves["eval"]["success"][-1]) == 2
    assert (out / "curves.png").stat().st_size > 1000
    assert (out / "members" / "entropy_coef=0.01-seed1" / "policy.npz").is_file()
    assert [p.name for p in ckpt.list_checkpoints(out)] == ["ckpt_000000006.npz", "ckpt_000000008.npz"]
    config = json.loads((out / "config.json").read_text())
    assert config["grid"] == {"seeds": [1], "sets": [["ppo.entropy_coef", [0.0, 0.01]]]}
    for bad, match in ((["--set", "ppo.num_envs=1,2"], "--set must be"),
                       (["--set", "ppo.gamma=nan"], "distinct finite"),
                       (["--seeds", "0,0"], "--seeds"),
                       (["--set", "ppo.gamma=2"], "ppo.gamma"),
                       (["--ppo.total-timesteps", "0"], "ppo.total_timesteps must be >= 1"),
                       (["--ppo.num-envs", "many"], "--ppo.num-envs"),
                       (["--out", str(out)], "already holds")):
        capsys.readouterr()
        assert sweep_cli.main(["--preset", "tiny", *bad]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error:") and match in err and "\n" not in err, err


@pytest.mark.slow
def test_a_stopped_sweep_leaves_its_curves_and_a_checkpoint(stopped_sweep):
    out, seen = stopped_sweep
    # After the first evaluation, before any checkpoint, the curves are on disk.
    assert seen["checkpoints_before"] == []
    assert seen["curves_before"]["members"] == NAMES and len(seen["curves_before"]["eval"]["success"]) == 1
    # SIGTERM during the second chunk: it finishes, is checkpointed, and the sweep stops there.
    assert seen["code"] == errors.EXIT_STOPPED == 143
    last = seen["stderr"].strip().splitlines()[-1]
    assert last.startswith("stopped by SIGTERM after 1,024 of 2,048") and f"--resume {out}" in last, last
    assert "checkpoints/ckpt_000000004.npz" in seen["files"] and "config.json" in seen["files"]
    assert "results.json" not in seen["files"] and "members" not in seen["files"]
    assert len(seen["curves_after"]["env_steps"]) == len(seen["curves_after"]["eval"]["success"]) == 2
    with pytest.raises(ckpt.CheckpointError, match="a sweep's 2 members"):
        ckpt.load_policy(out)


def _without_times(curves: dict) -> dict:
    return {**curves, "wall_s": None, "eval": {**curves["eval"], "wall_s": None}}


@pytest.mark.slow
def test_a_resumed_sweep_matches_the_uninterrupted_one(cli_sweep, stopped_sweep, capsys):
    out, _ = stopped_sweep
    # A newer checkpoint cut short is set aside and the one before it used, as train --resume does.
    (out / "checkpoints" / "ckpt_000000006.npz").write_bytes(b"PK\x03\x04 cut short")
    capsys.readouterr()
    assert sweep_cli.main(["--resume", str(out)]) == 0
    assert "ckpt_000000006.npz is damaged" in capsys.readouterr().err
    assert (out / "checkpoints" / "ckpt_000000006.npz.damaged").is_file()
    whole, resumed = (json.loads((d / "results.json").read_text()) for d in (cli_sweep, out))
    for key in ("members", "settings", "nan_members"):
        assert resumed[key] == whole[key], key
    assert resumed["timing"]["segments"] == 2
    whole, resumed = (json.loads((d / "curves.json").read_text()) for d in (cli_sweep, out))
    assert len(resumed["env_steps"]) == 4 and _without_times(resumed) == _without_times(whole)
    for name in NAMES:
        a, b = (np.load(d / "members" / name / "policy.npz") for d in (cli_sweep, out))
        assert a.files == b.files
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"{name} {k}")
    # The whole state at the end (Adam moments, environments, keys) too.
    a, b = (np.load(ckpt.list_checkpoints(d)[-1]) for d in (cli_sweep, out))
    leaves = [k for k in a.files if k.startswith("leaf_")]
    assert leaves == [k for k in b.files if k.startswith("leaf_")]
    for k in leaves:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_resume_refuses_a_finished_sweep_and_other_folders(cli_sweep, tmp_path, capsys):
    before = {p: p.stat().st_mtime_ns for p in cli_sweep.rglob("*")}
    (tmp_path / "empty").mkdir()
    (tmp_path / "run").mkdir()  # a training run's folder
    (tmp_path / "run" / "config.json").write_text(json.dumps({"config": {}, "preset": "tiny"}))
    (tmp_path / "damaged").mkdir()
    (tmp_path / "damaged" / "config.json").write_text('{"config": {"ppo"')
    for argv, match in ((["--resume", str(cli_sweep)], "holds a finished sweep (results.json)"),
                        (["--resume", str(tmp_path / "run")], "not a sweep's folder"),
                        (["--resume", str(tmp_path / "empty")], "no config.json"),
                        (["--resume", str(tmp_path / "nothing")], "is not a folder"),
                        (["--resume", str(tmp_path / "damaged")], "is damaged"),
                        (["--resume", str(cli_sweep), "--seeds", "2"], "nothing else may be given"),
                        (["--resume"], "needs the folder"),
                        (["--preset", "tiny", "--out", str(tmp_path / "damaged")],
                         "already holds a sweep: continue it with --resume")):
        capsys.readouterr()
        assert sweep_cli.main(argv) == errors.EXIT_USAGE, argv
        err = capsys.readouterr().err.strip()
        assert err.startswith("error:") and match in err and "\n" not in err, err
    assert {p: p.stat().st_mtime_ns for p in cli_sweep.rglob("*")} == before


@pytest.mark.slow
def test_a_collision_budget_of_one_is_no_budget():
    """`--set ppo.collision_budget=1,0`: budget 1 never binds and trains what the plain trainer
    trains; budget 0 charges the collisions a tiny policy makes, so its multiplier rises (the
    floor raised to 2 cm under the flight height, so that a dip is a collision)."""
    config = dataclasses.replace(TINY, env=dataclasses.replace(TINY.env, min_altitude_m=0.98))
    members = sweep.make_members([0], {"ppo.collision_budget": [1.0, 0.0]})
    result = sweep.run_sweep(config, members, log=lambda m: None)
    plain, _ = jax.jit(make_train(config, NavEnv(config.env)).train)(jax.random.PRNGKey(0))
    for x, y in zip(_leaves(result.params, 0), _leaves(plain.params)):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5)
    multiplier = np.asarray(result.curves["train"]["constraint/multiplier"])  # (chunks, members)
    collisions = np.asarray(result.curves["train"]["episode/collision"])
    assert np.all(multiplier[:, 0] == 0.0)
    assert collisions[:, 1].max() > 0 and multiplier[-1, 1] > 0
    with pytest.raises(ConfigError, match="ppo.collision_budget"):
        sweep.run_sweep(TINY, sweep.make_members([0], {"ppo.collision_budget": [-1.0, 0.1]}),
                        log=lambda m: None)
