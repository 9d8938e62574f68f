"""`python -m mjxnav.train` on the tiny preset: outputs, resume, bad input, NaN handling."""

import dataclasses
import json
import shutil
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from mjxnav.learn import checkpoint as ckpt
from mjxnav.learn import ppo
from mjxnav.runs import training
from mjxnav.task import observation
from mjxnav import errors
from mjxnav.cli import train as train_cli

TINY_STEPS = 16 * 16 * 4  # 4 iterations = 2 chunks of the tiny preset


def _run(tmp_path, name, *args):
    run_dir = tmp_path / name
    code = train_cli.main(["--preset", "tiny", "--run-dir", str(run_dir), *args])
    return code, run_dir


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("train")
    code, run_dir = _run(tmp, "full")
    assert code == 0
    return run_dir


@pytest.mark.slow
def test_run_directory_contents(full_run):
    for name in ("config.json", "meta.json", "metrics.jsonl", "policy.json", "policy.npz",
                 "summary.json", "eval/results.json", "eval/results.md"):
        assert (full_run / name).is_file(), name
    assert list((full_run / "tb").iterdir())
    meta = json.loads((full_run / "meta.json").read_text())
    assert {"jax", "mujoco", "mujoco-mjx", "brax", "flax", "optax"} <= set(meta["versions"])
    assert meta["device"]["backend"] == "cpu"
    config = json.loads((full_run / "config.json").read_text())
    assert config["preset"] == "tiny" and config["config"]["ppo"]["num_envs"] == 16
    lines = [json.loads(line) for line in (full_run / "metrics.jsonl").read_text().splitlines()]
    records, final = lines[:-1], lines[-1]
    assert [r["iteration"] for r in records] == [2, 4]
    assert all(np.isfinite(r["ppo/loss"]) and "episode/success" in r for r in records)
    assert "compile_s" in records[0] and "compile_s" not in records[1]
    assert 0 < records[0]["since_start_s"] < records[1]["since_start_s"]
    assert final["final_eval"] and final["env_steps"] == TINY_STEPS
    assert final["eval/since_start_s"] > records[1]["since_start_s"]
    summary = json.loads((full_run / "summary.json").read_text())
    assert summary["env_steps"] == TINY_STEPS
    assert summary["compilations_of_train_chunk"] == 1, "train_chunk recompiled"
    assert 0.0 <= summary["eval"]["success_rate"] <= 1.0 and summary["eval"]["trials"] == 8


def test_policy_roundtrip(full_run):
    policy = ckpt.load_policy(full_run)
    from_ckpt = ckpt.load_policy(ckpt.list_checkpoints(full_run)[-1])
    obs = jax.random.uniform(jax.random.PRNGKey(0), (5, observation.layout(policy.env_config).size), minval=-1)
    a = policy.networks.act(policy.params, obs, deterministic=True)
    b = from_ckpt.networks.act(from_ckpt.params, obs, deterministic=True)
    np.testing.assert_allclose(a, b, atol=1e-6)
    # The documented numpy-only forward pass gives the same action.
    arrays = np.load(full_run / "policy.npz")
    x = np.asarray(obs)
    layers = sorted({k.rsplit("/", 1)[0] for k in arrays.files if k.startswith("actor/")},
                    key=lambda k: int(k.rsplit("_", 1)[1]))
    for i, layer in enumerate(layers):
        x = x @ arrays[f"{layer}/kernel"] + arrays[f"{layer}/bias"]
        if i < len(layers) - 1:
            x = np.where(x > 0, x, 0.01 * x)
    np.testing.assert_allclose(np.clip(x, -1, 1), a, atol=1e-5)


@pytest.mark.slow
def test_resume_reproduces_uninterrupted_run(full_run, tmp_path):
    code, half = _run(tmp_path, "half", "--ppo.total-timesteps", str(TINY_STEPS // 2))
    assert code == 0
    assert train_cli.main(["--resume", str(half), "--ppo.total-timesteps", str(TINY_STEPS)]) == 0
    a = np.load(ckpt.list_checkpoints(full_run)[-1])
    b = np.load(ckpt.list_checkpoints(half)[-1])
    leaves = [k for k in a.files if k.startswith("leaf_")]
    assert leaves == [k for k in b.files if k.startswith("leaf_")]
    for k in leaves:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    rows = [json.loads(line) for line in (half / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows if not r.get("final_eval")] == [2, 4]


@pytest.mark.slow
def test_resume_of_run_written_before_rename(full_run, tmp_path):
    """A run whose config.json and checkpoints hold the keys before issue 14's renames
    (env.arena = scenario name, env.arena_config, eval_arena) resumes to the same result."""
    from test_config import old_keys

    code, half = _run(tmp_path, "half", "--ppo.total-timesteps", str(TINY_STEPS // 2))
    assert code == 0
    saved = json.loads((half / "config.json").read_text())
    saved["config"] = old_keys(saved["config"])
    (half / "config.json").write_text(json.dumps(saved))
    for path in ckpt.list_checkpoints(half):
        arrays = dict(np.load(path))
        meta = json.loads(arrays["meta"].tobytes().decode())
        meta["config"] = old_keys(meta["config"])
        arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
        with open(path, "wb") as f:
            np.savez(f, **arrays)
    assert train_cli.main(["--resume", str(half), "--ppo.total-timesteps", str(TINY_STEPS)]) == 0
    a = np.load(ckpt.list_checkpoints(full_run)[-1])
    b = np.load(ckpt.list_checkpoints(half)[-1])
    for k in [k for k in a.files if k.startswith("leaf_")]:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.mark.parametrize("args,needle", [
    (["--preset", "huge"], "preset must be one of"),
    (["--preset", "tiny", "--scenario", "7x7"], "env.scenario"),
    (["--preset", "tiny", "--ppo.num-envs", "0"], "ppo.num_envs must be >= 1"),
    (["--preset", "tiny", "--env.lidar.fov-deg", "400"], "env.lidar.fov_deg must be in (0, 360]"),
    (["--preset", "tiny", "--ppo.lidar-encoder", "conv", "--ppo.conv-kernels", "8", "4", "4",
      "--ppo.conv-strides", "4", "2", "1"], "ppo.conv_kernels must be one width per layer"),
    (["--preset", "tiny", "--ppo.lidar-encoder", "conv", "--env.lidar.num-beams", "10"],
     "ppo.conv_kernels must be a stack"),
    (["--preset", "tiny", "--ppo.lidar-encoder", "cnn"], "lidar-encoder"),
    (["--preset", "tiny", "--ppo.lidar-encoder", "minpool", "--ppo.pool-beams", "0"],
     "ppo.pool_beams must be a whole number >= 1"),
    (["--preset", "tiny", "--ppo.lidar-encoder", "convpool", "--ppo.pool-beams", "500"],
     "ppo.pool_beams must be in [1, 417]"),
    (["--preset", "tiny", "--env.arena.random-num-cylinders", "9"], "random_num_cylinders"),
    (["--preset", "tiny", "--run-dir", "/proc/mjxnav-run"], "is not writable"),
    (["--resume", "/nonexistent/run"], "not a run directory"),
])
def test_bad_input_one_line_and_exit_2(args, needle, capsys):
    assert train_cli.main(args) == errors.EXIT_USAGE
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and needle in err[0], err


def test_existing_run_and_incompatible_checkpoint(full_run, tmp_path, capsys):
    assert train_cli.main(["--preset", "tiny", "--run-dir", str(full_run)]) == errors.EXIT_USAGE
    assert "already holds a run" in capsys.readouterr().err
    # A run directory whose config no longer matches its checkpoint.
    other = tmp_path / "other"
    shutil.copytree(full_run, other)
    config = json.loads((other / "config.json").read_text())
    config["config"]["ppo"]["hidden_sizes"] = [8, 8]
    (other / "config.json").write_text(json.dumps(config))
    assert train_cli.main(["--resume", str(other)]) == errors.EXIT_USAGE
    assert "another configuration" in capsys.readouterr().err
    # Loading a checkpoint into a state of another shape names the array that differs.
    path = ckpt.list_checkpoints(full_run)[-1]
    n = ckpt.read_checkpoint_meta(path)["num_leaves"]
    with pytest.raises(ckpt.CheckpointError, match="different configuration"):
        ckpt.load_checkpoint(path, [np.zeros(1)] * (n - 1))
    with pytest.raises(ckpt.CheckpointError, match="array 0 is"):
        ckpt.load_checkpoint(path, [np.zeros((7, 7), np.float32)] * n)


def _assert_same_actor_everywhere_and_it_flies(run_dir, policy, from_ckpt):
    """The policy.json actor, the last checkpoint's and NumPy's from policy.npz act alike, and
    the policy flies an evaluation."""
    from mjxnav import evaluation
    from mjxnav.deploy.export import NumpyPolicy

    obs = jax.random.uniform(jax.random.PRNGKey(0), (5, observation.layout(policy.env_config).size), minval=-1)
    a = policy.networks.act(policy.params, obs, deterministic=True)
    np.testing.assert_allclose(from_ckpt.networks.act(from_ckpt.params, obs, deterministic=True), a,
                               atol=1e-6)
    np.testing.assert_allclose(NumpyPolicy.from_npz(run_dir / "policy.npz")(np.asarray(obs)), a,
                               atol=1e-5)
    summaries, _ = evaluation.evaluate(policy, ("6x6",), trials=4, seed=1)
    assert summaries["6x6"]["trials"] == 4 and 0.0 <= summaries["6x6"]["success_rate"] <= 1.0


@pytest.mark.slow
def test_conv_encoder_trains_and_its_policy_loads_and_evaluates(tmp_path):
    """`--ppo.lidar-encoder conv` (smaller convolutions than the defaults): the run finishes,
    and its policy.json and last checkpoint load the conv actor, which flies an evaluation."""
    code, run_dir = _run(tmp_path, "conv", "--ppo.lidar-encoder", "conv", "--ppo.conv-channels",
                         "4", "8", "--ppo.conv-kernels", "9", "5", "--ppo.conv-strides", "5", "3")
    assert code == 0
    config = json.loads((run_dir / "config.json").read_text())["config"]["ppo"]
    assert (config["lidar_encoder"], config["conv_channels"]) == ("conv", [4, 8])
    policy = ckpt.load_policy(run_dir)
    from_ckpt = ckpt.load_policy(ckpt.list_checkpoints(run_dir)[-1])
    assert policy.networks.actor.encoder.strides == (5, 3)
    assert set(policy.params.actor["params"]) == {"LidarConv_0", "MLP_0"}
    _assert_same_actor_everywhere_and_it_flies(run_dir, policy, from_ckpt)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["env_steps"] == TINY_STEPS and summary["eval"]["trials"] == 8


@pytest.mark.slow
def test_cli_process_has_no_traceback(tmp_path):
    out = subprocess.run([sys.executable, "-m", "mjxnav.train", "--preset", "tiny", "--ppo.gamma", "2"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 2
    assert "Traceback" not in out.stderr and "ppo.gamma must be in (0, 1]" in out.stderr


def test_nan_stops_and_keeps_last_good_checkpoint(tmp_path, monkeypatch, capsys):
    real = ppo.make_train

    def poisoned(config, env, axis_name=None):
        trainer = real(config, env, axis_name)
        calls = []

        def train_chunk(state):
            state, metrics = trainer.train_chunk(state)
            calls.append(1)
            if len(calls) == 2:
                metrics = {**metrics, "nan": metrics["nan"] + 1.0}
            return state, metrics

        return dataclasses.replace(trainer, train_chunk=train_chunk)

    monkeypatch.setattr(ppo, "make_train", poisoned)
    code, run_dir = _run(tmp_path, "nan")
    assert code == errors.EXIT_NAN
    assert "NaN" in capsys.readouterr().err
    kept = ckpt.list_checkpoints(run_dir)
    assert [p.name for p in kept] == ["ckpt_000000002.npz"]
    assert not (run_dir / "policy.npz").exists()


@pytest.mark.slow
def test_short_navenv_training_improves_return():
    """Half a minute of PPO on NavEnv with the cpu preset's settings: the mean return of the
    episodes that end rises well above that of the first, nearly random, iterations."""
    from mjxnav.config import preset
    from mjxnav.task.env import NavEnv

    cfg = preset("cpu")
    cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, total_timesteps=8192 * 40),
                              iterations_per_chunk=10)
    trainer = ppo.make_train(cfg, NavEnv(cfg.env))
    state = trainer.init(jax.random.PRNGKey(0))
    returns, counts = [], []
    for _ in range(trainer.num_chunks):
        state, metrics = trainer.train_chunk(state)
        returns.append(np.asarray(metrics["episode/return"]))
        counts.append(np.asarray(metrics["episode/count"]))
    returns, counts = np.concatenate(returns), np.concatenate(counts)

    def mean_return(sl):
        return float(np.sum(returns[sl] * counts[sl]) / np.sum(counts[sl]))

    first, last = mean_return(slice(0, 5)), mean_return(slice(-10, None))
    print(f"mean episode return: first 5 iterations {first:.2f}, last 10 {last:.2f}")
    assert last > first + 2.0, (first, last)


@pytest.mark.slow
def test_convpool_encoder_trains_and_its_policy_loads_and_evaluates(tmp_path):
    """`--ppo.lidar-encoder convpool` (42 sectors of 10 beams beside small convolutions): the
    run finishes, policy.json and the last checkpoint give the same actor, NumPy runs it from its
    files, and it flies an evaluation."""
    code, run_dir = _run(tmp_path, "convpool", "--ppo.lidar-encoder", "convpool",
                         "--ppo.pool-beams", "10", "--ppo.conv-channels", "4", "8",
                         "--ppo.conv-kernels", "9", "5", "--ppo.conv-strides", "5", "3")
    assert code == 0
    config = json.loads((run_dir / "config.json").read_text())["config"]["ppo"]
    assert (config["lidar_encoder"], config["pool_beams"]) == ("convpool", 10)
    policy = ckpt.load_policy(run_dir)
    from_ckpt = ckpt.load_policy(ckpt.list_checkpoints(run_dir)[-1])
    assert (policy.networks.actor.encoder.beams, policy.networks.actor.encoder.strides) == (10, (5, 3))
    # 417 beams -> 82 -> 26 positions of 8 channels, beside 42 sectors and the other 6 values
    assert policy.params.actor["params"]["MLP_0"]["Dense_0"]["kernel"].shape[0] == 42 + 26 * 8 + 6
    _assert_same_actor_everywhere_and_it_flies(run_dir, policy, from_ckpt)


@pytest.mark.slow
def test_pool_encoder_trains_and_its_policy_loads_and_evaluates(tmp_path):
    """`--ppo.lidar-encoder minpool --ppo.pool-beams 10` (42 sectors): the run finishes, its
    policy.json and last checkpoint give the same min-pool actor, NumPy runs it from its files,
    and it flies an evaluation."""
    code, run_dir = _run(tmp_path, "pool", "--ppo.lidar-encoder", "minpool", "--ppo.pool-beams", "10")
    assert code == 0
    config = json.loads((run_dir / "config.json").read_text())["config"]["ppo"]
    assert (config["lidar_encoder"], config["pool_beams"]) == ("minpool", 10)
    policy = ckpt.load_policy(run_dir)
    from_ckpt = ckpt.load_policy(ckpt.list_checkpoints(run_dir)[-1])
    assert policy.networks.actor.encoder.beams == 10
    assert policy.params.actor["params"]["MLP_0"]["Dense_0"]["kernel"].shape[0] == 42 + 6
    _assert_same_actor_everywhere_and_it_flies(run_dir, policy, from_ckpt)


@pytest.mark.slow
def test_eval_warmup_compiles_even_when_its_thread_starts_late(tmp_path, monkeypatch):
    """The warm-up's thread may run only after the run has recorded it, even after the first
    chunk (which takes the state it was started from by donation) has run: here it waits
    until the first chunk's record is written. It must still fly the evaluation, without
    waiting for itself (before the fix it joined its own thread and compiled nothing)."""
    run = training.EvalWarmup._run
    metrics = tmp_path / "late" / "metrics.jsonl"

    def late(self, evaluate):
        deadline = time.time() + 120.0
        while not metrics.exists() and time.time() < deadline:
            time.sleep(0.05)
        run(self, evaluate)

    monkeypatch.setattr(training.EvalWarmup, "_run", late)
    code, run_dir = _run(tmp_path, "late", "--eval-every-chunks", "0", "--no-compile-cache")
    assert code == 0
    assert metrics.exists()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["eval_warmup_error"] is None
    assert summary["eval_warmup_s"] is not None
