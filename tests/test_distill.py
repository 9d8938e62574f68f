"""DAgger from the privileged planner (`mjxnav.runs.distill`, `python -m mjxnav.distill`) at toy
sizes: the data path against the planner recomputed on the recorded states, the ring buffer,
the fit, determinism, the saved policy (evaluate, ONNX), `train --init-policy` and the
critic's warm-up, and the command lines' one-line errors."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers.toy_env import ToyEnv

from mjxnav import errors
from mjxnav.cli import distill as distill_cli
from mjxnav.cli import train as train_cli
from mjxnav.config import ConfigError, DistillConfig, PPOConfig, TrainConfig, preset
from mjxnav.evaluation.planners import PrivilegedPlanner
from mjxnav.learn import checkpoint as ckpt
from mjxnav.learn.ppo import make_train
from mjxnav.runs import distill, training

STEPS, EPISODES = 80, 6
CONFIG = dataclasses.replace(preset("tiny"), env=dataclasses.replace(
    preset("tiny").env, scenario="random", episode_steps=STEPS))
DISTILL = DistillConfig(iterations=2, episodes_per_iteration=EPISODES, dataset_iterations=2,
                        epochs=2, minibatch_size=64, eval_every=0, eval_trials=2)
TOY_ARGS = ["--preset", "tiny", "--scenario", "random", "--env.episode-steps", str(STEPS),
            "--distill.iterations", "2", "--distill.episodes-per-iteration", str(EPISODES),
            "--distill.dataset-iterations", "2", "--distill.epochs", "2",
            "--distill.minibatch-size", "64", "--distill.eval-trials", "2"]


@pytest.fixture(scope="module")
def distiller():
    return distill.make_distiller(CONFIG, DISTILL)


@pytest.fixture(scope="module")
def policy_dir(distiller, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("distill") / "run"
    run_dir.mkdir()
    summary = distill.run(CONFIG, DISTILL, run_dir, "tiny", distiller, log=lambda msg: None)
    assert summary["compilations"] == {"collect": 1, "fit": 1}, "an iteration recompiled"
    return run_dir


def expert_labels(env_config, flown):
    """The privileged planner's actions (T, N, 2) at the recorded states, recomputed: its plan
    of each layout, and per step the position and velocity the step began from (the layout's
    start at rest on the first)."""
    planner = PrivilegedPlanner(env_config=env_config)
    plans = jax.vmap(planner.plan)(flown.layouts)
    xy = jnp.concatenate([flown.layouts.start[None], flown.position[:-1, :, :2]])
    velocity = jnp.concatenate([jnp.zeros_like(flown.velocity[:1, :, :2]), flown.velocity[:-1, :, :2]])
    command = jax.vmap(planner.command)
    return np.stack([command(plans, flown.layouts, xy[t], velocity[t]) for t in range(len(xy))])


def check_alive_stops_at_episode_end(flown):
    alive = np.asarray(flown.alive)
    assert np.all(alive[0]) and np.all(alive[1:] <= alive[:-1]), "alive is each episode's prefix"
    np.testing.assert_array_equal(alive.sum(axis=0), np.asarray(flown.outcome["length"]))


@pytest.mark.slow  # end-to-end size: the slow tier (the fast one stays under 5 minutes)
def test_beta_one_flies_the_expert_and_records_its_labels(distiller, fresh_seed):
    state = distiller.init(jax.random.PRNGKey(fresh_seed))
    flown, expert_episode = distiller.rollout(state)  # iteration 0: beta = 1
    assert np.all(expert_episode)
    sample, alive = flown.extras, np.asarray(flown.alive)
    np.testing.assert_array_equal(sample.action, sample.label)
    want = expert_labels(CONFIG.env, flown)
    np.testing.assert_allclose(np.asarray(sample.label)[alive], want[alive], atol=1e-5)
    # The observation is the state's own: its goal offset is the goal from the recorded position.
    goal = distiller.env.obs_layout.decode(np.asarray(sample.obs), "goal")
    xy = np.concatenate([flown.layouts.start[None], flown.position[:-1, :, :2]])
    np.testing.assert_allclose(goal[alive], (np.asarray(flown.layouts.goal)[None] - xy)[alive], atol=1e-4)
    check_alive_stops_at_episode_end(flown)


@pytest.mark.slow  # end-to-end size: the slow tier (the fast one stays under 5 minutes)
def test_beta_zero_flies_the_student_mean_and_labels_stay_the_experts(distiller, fresh_seed):
    state = distiller.init(jax.random.PRNGKey(fresh_seed))
    # A student that flies diagonally at full speed, so that episodes end early on walls.
    actor = jax.tree.map(lambda x: x, state.params.actor)
    actor["params"]["MLP_0"]["Dense_2"]["bias"] = jnp.array([2.0, 2.0])
    state = state.replace(params=state.params.replace(actor=actor), iteration=jnp.int32(1000))
    assert float(distill.beta(DISTILL, 1000)) == 0.0
    flown, expert_episode = distiller.rollout(state)
    assert not np.any(expert_episode)
    sample, alive = flown.extras, np.asarray(flown.alive)
    mean = np.clip(distiller.networks.policy(state.params, sample.obs)[0], -1, 1)
    np.testing.assert_allclose(sample.action, mean, atol=1e-6)
    want = expert_labels(CONFIG.env, flown)
    np.testing.assert_allclose(np.asarray(sample.label)[alive], want[alive], atol=1e-5)
    assert not np.allclose(np.asarray(sample.action)[alive], want[alive], atol=0.1)
    assert np.any(alive.sum(axis=0) < STEPS), "no episode ended early"
    check_alive_stops_at_episode_end(flown)


def test_ring_buffer_keeps_the_last_k_iterations(fresh_seed):
    rng = np.random.default_rng(fresh_seed)
    data = distill.Dataset.create(slots=3, samples=4 * 2, obs_size=5)
    kept = {}
    for i in range(5):
        obs = rng.normal(size=(4, 2, 5)).astype(np.float32)
        alive = rng.random((4, 2)) < 0.5
        sample = distill.Sample(obs=jnp.asarray(obs), label=jnp.asarray(obs[..., :2]), action=None)
        data = distill.insert(data, sample, jnp.asarray(alive))
        kept[i] = (obs.reshape(8, 5), alive.reshape(8))
    assert int(data.filled) == 5
    for slot, i in enumerate((3, 4, 2)):  # iteration i went to slot i % 3; 0 and 1 were replaced
        np.testing.assert_array_equal(data.obs[slot], kept[i][0])
        np.testing.assert_array_equal(data.label[slot], kept[i][0][:, :2])
        np.testing.assert_array_equal(data.alive[slot], kept[i][1])


def dataset_loss(distiller, state):
    data = state.dataset
    return float(distill.bc_loss(distiller.networks, state.params.actor,
                                 data.obs.reshape(-1, data.obs.shape[-1]), data.label.reshape(-1, 2),
                                 data.alive.reshape(-1).astype(jnp.float32)))


def test_fit_lowers_the_loss_and_the_student_approaches_the_expert(distiller):
    state, stats = distiller.collect(distiller.init(jax.random.PRNGKey(3)))
    assert stats["data/samples"] == stats["data/new_samples"] > 0
    frozen = state.dataset
    losses = [dataset_loss(distiller, state)]
    for _ in range(3):
        state = state.replace(dataset=frozen, iteration=jnp.int32(0))
        state, metrics = distiller.fit(state)
        losses.append(dataset_loss(distiller, state))
        frozen = state.dataset
    assert losses[-1] < 0.3 * losses[0] and losses[1] < losses[0], losses
    assert float(metrics["bc/loss"]) < float(metrics["bc/loss_first_epoch"])


def test_fit_learns_a_toy_mapping(distiller, fresh_seed):
    """Labels a smooth function of two observation values (the others 0): the student's actions
    approach them on fresh inputs."""
    state = distiller.init(jax.random.PRNGKey(fresh_seed))
    shape = state.dataset.obs.shape
    key_obs, key_test = jax.random.split(jax.random.PRNGKey(fresh_seed))

    def target(obs):
        return 0.8 * jnp.tanh(2.0 * obs[..., :2])

    def inputs(key, shape):
        return jnp.zeros(shape).at[..., :2].set(jax.random.uniform(key, (*shape[:-1], 2), minval=-1.0))

    obs = inputs(key_obs, shape)
    alive = jnp.ones(shape[:2], bool).at[1].set(False)  # one slot empty: it must not count
    label = jnp.where(alive[..., None], target(obs), 5.0)
    test = inputs(key_test, (500, shape[-1]))

    def error(params):
        return float(jnp.mean((distiller.networks.policy(params, test)[0] - target(test)) ** 2))

    before = error(state.params)
    state = state.replace(dataset=distill.Dataset(obs=obs, label=label, alive=alive,
                                                  filled=jnp.int32(1)))
    for _ in range(25):  # fit donates the state: the dataset comes back unchanged
        state, _ = distiller.fit(state)
    assert error(state.params) < 0.1 * before, (before, error(state.params))


def test_same_seed_same_student(distiller):
    def student(seed):
        state = distiller.init(jax.random.PRNGKey(seed))
        for _ in range(2):
            state, _ = distiller.collect(state)
            state, _ = distiller.fit(state)
        return jax.tree.leaves(state.params.actor)

    a, b, c = student(5), student(5), student(6)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))


def test_policy_directory_loads_evaluates_and_exports(policy_dir):
    pytest.importorskip("onnxruntime")
    from mjxnav.deploy import export

    for name in ("config.json", "meta.json", "metrics.jsonl", "policy.json", "policy.npz",
                 "summary.json", "eval/results.json"):
        assert (policy_dir / name).is_file(), name
    records = [json.loads(line) for line in (policy_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in records] == [1, 2, 2] and records[-1]["final_eval"]
    assert records[0]["beta"] == 1.0 and records[0]["student/success"] is None
    assert records[1]["student/episodes"] + records[1]["expert/episodes"] == EPISODES
    policy = ckpt.load_policy(policy_dir)
    np.testing.assert_allclose(policy.params.log_std, 0.5 * np.log(CONFIG.ppo.action_variance) * np.ones(2))
    results = json.loads((policy_dir / "eval/results.json").read_text())
    assert results["scenarios"][CONFIG.eval_scenario]["trials"] == DISTILL.eval_trials
    session = export.onnx_session(export.export(policy, policy_dir / "policy.onnx"))
    obs = np.random.default_rng(0).uniform(-1, 1, (300, policy.networks.observation_size)).astype(np.float32)
    want = np.asarray(policy.networks.act(policy.params, jnp.asarray(obs), None, True))
    assert np.max(np.abs(session.run(None, {"obs": obs})[0] - want)) <= 1e-5


def test_init_policy_loads_the_actor_bit_for_bit(policy_dir):
    cfg = dataclasses.replace(preset("tiny"), init_policy=str(policy_dir))
    built = training.build(cfg)
    fresh = built.trainer.init(jax.random.PRNGKey(0))
    state = training.with_init_policy(built.trainer, fresh, built.init_params)
    saved = ckpt.load_policy(policy_dir).params
    for got, want in zip(jax.tree.leaves((state.params.actor, state.params.log_std)),
                         jax.tree.leaves((saved.actor, saved.log_std))):
        np.testing.assert_array_equal(got, want)
    critic = built.trainer.init(jax.random.PRNGKey(0)).params.critic  # fresh, not the saved one
    assert all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(state.params.critic),
                                                    jax.tree.leaves(critic)))


@pytest.mark.parametrize("args,needle", [
    (["--ppo.hidden-sizes", "16", "16"], "its actor has ppo.hidden_sizes (32, 32)"),
    (["--ppo.lidar-encoder", "minpool"], "its actor has ppo.lidar_encoder 'mlp'"),
    (["--env.goal-scale-m", "5"], "its observation differs"),
])
def test_mismatched_init_policy_is_refused_in_one_line(policy_dir, tmp_path, args, needle, capsys):
    code = train_cli.main(["--preset", "tiny", "--init-policy", str(policy_dir),
                           "--run-dir", str(tmp_path / "run"), *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == errors.EXIT_USAGE and len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "run" / "config.json").exists()


def test_frozen_actor_iterations_train_the_critic_only():
    cfg = TrainConfig(ppo=PPOConfig(num_envs=16, unroll_length=8, num_minibatches=2, num_epochs=2,
                                    hidden_sizes=(16, 16), action_std="learned",
                                    actor_frozen_iterations=2, total_timesteps=16 * 8 * 3),
                      iterations_per_chunk=1)
    trainer = make_train(cfg, ToyEnv())
    state = trainer.init(jax.random.PRNGKey(0))
    start = jax.tree.map(np.asarray, state.params)
    for i in range(3):
        state, _ = trainer.train_chunk(state)
        frozen = i < 2
        same = [np.array_equal(x, y) for x, y in zip(jax.tree.leaves((state.params.actor, state.params.log_std)),
                                                    jax.tree.leaves((start.actor, start.log_std)))]
        assert all(same) if frozen else not any(same), i
        assert not np.array_equal(jax.tree.leaves(state.params.critic)[0], jax.tree.leaves(start.critic)[0])


@pytest.mark.parametrize("args,needle", [
    (["--distill.beta-decay", "2"], "distill.beta_decay must be in [0, 1]"),
    (["--distill.iterations", "0"], "distill.iterations must be a whole number in [1,"),
    (["--distill.seed", "12345"], "distill.eval_seed must be distinct from distill.seed"),
    (["--distill.student-noise-std", "-1"], "distill.student_noise_std must be in [0, 1]"),
    (["--distill.epochs", "two"], "epochs"),
    (["--distill.no-such-field", "1"], "no-such-field"),
    (["--scenario", "dynamic"], "env.scenario must be static"),
    (["--env.obs-frame", "heading"], "obs_frame 'world'"),
    (["--init-policy", "runs/x"], "--init-policy is for mjxnav.train"),
])
def test_bad_distill_input_one_line_and_exit_2(args, needle, tmp_path, capsys):
    code = distill_cli.main([*TOY_ARGS, "--run-dir", str(tmp_path / "run"), *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == errors.EXIT_USAGE and len(err) == 1 and err[0].startswith("error: "), err
    assert needle in err[0], err
    assert not (tmp_path / "run").exists()


def test_distill_config_checks_itself():
    with pytest.raises(ConfigError, match="distill.minibatch_size must be a whole number"):
        DistillConfig(minibatch_size=0)
    with pytest.raises(ConfigError, match="distill.learning_rate must be a finite number"):
        DistillConfig(learning_rate=float("nan"))
    with pytest.raises(ConfigError, match="distill.learning_rate must be > 0"):
        DistillConfig(learning_rate=0.0)


def test_split_distill_options():
    mine, rest = distill_cli.split_distill_options(
        ["--distill.iterations", "3", "--ppo.hidden-sizes", "8", "8", "--distill.beta-decay=0.3"])
    assert mine == ["--iterations", "3", "--beta-decay=0.3"]
    assert rest == ["--ppo.hidden-sizes", "8", "8"]


@pytest.mark.slow
def test_cli_end_to_end(tmp_path):
    """distill -> evaluate -> export -> train --init-policy, each a command line, at toy size."""
    import subprocess
    import sys

    run_dir = tmp_path / "dagger"

    def python(*args):
        out = subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, check=False,
                             timeout=600)
        assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr[-2000:]
        return out

    out = python("mjxnav.distill", *TOY_ARGS, "--distill.eval-every", "1", "--run-dir", str(run_dir))
    assert "[  2/2]" in out.stderr and "held-out" in out.stderr
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["compilations"] == {"collect": 1, "fit": 1} and summary["samples"] > 0
    python("mjxnav.evaluate", "--policy", str(run_dir), "--scenarios", "random", "--trials", "2",
           "--no-figures", "--out", str(tmp_path / "eval"))
    assert (tmp_path / "eval" / "results.json").is_file()
    pytest.importorskip("onnx")
    python("mjxnav.export", "--policy", str(run_dir), "--out", str(tmp_path / "policy.onnx"))
    assert (tmp_path / "policy.onnx").is_file()
    python("mjxnav.train", "--preset", "tiny", "--init-policy", str(run_dir),
           "--ppo.actor-frozen-iterations", "2", "--run-dir", str(tmp_path / "ppo"))
    assert ckpt.load_policy(tmp_path / "ppo").params.actor is not None


def test_student_critic_has_the_shape_ppo_loads(tmp_path):
    """With `ppo.privileged_critic` (the gpu preset) the critic reads more than the observation:
    the saved student must carry a critic of that width, or `load_policy` and `--init-policy`
    refuse it."""
    from mjxnav.learn.networks import critic_input_size

    cfg = dataclasses.replace(CONFIG, ppo=dataclasses.replace(CONFIG.ppo, privileged_critic=True))
    student = distill.make_distiller(cfg, DISTILL)
    want = critic_input_size(cfg.env, cfg.ppo)
    assert want > student.env.observation_size
    assert student.networks.critic_input_size == want
    params = student.networks.init(jax.random.PRNGKey(0))
    ckpt.save_policy(tmp_path, params, cfg)
    assert ckpt.load_policy(tmp_path).networks.critic_input_size == want
