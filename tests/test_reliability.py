"""Issue 13: nothing lost, nothing silently wrong. Run-directory locks and unique names,
checkpoint verification and fallback, the newest policy for evaluate and render, one-line
errors for bad values and unreadable files, and summaries accumulated over resumed segments.
Everything on the tiny preset, on the CPU."""

import dataclasses
import json
from pathlib import Path
import os
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from mjxnav.learn import checkpoint as ckpt
from mjxnav.learn import ppo
from mjxnav import errors
from mjxnav.cli import train as train_cli
from mjxnav.runs import rundir

TINY_STEPS = 16 * 16 * 4  # 4 iterations = 2 chunks of the tiny preset
CHUNK = TINY_STEPS // 2


def _train(run_dir, *args):
    return train_cli.main(["--preset", "tiny", "--run-dir", str(run_dir), "--eval-trials", "2", *args])


def _one_error_line(capsys, needle):
    err = [line for line in capsys.readouterr().err.strip().splitlines() if line.startswith("error")]
    assert len(err) == 1 and needle in err[0], err
    return err[0]


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished tiny run: checkpoints at iterations 2 and 4, policy.json at 1024 steps."""
    run_dir = tmp_path_factory.mktemp("rel") / "finished"
    assert _train(run_dir) == 0
    return run_dir


def _copy(run_dir, tmp_path, name="copy"):
    out = tmp_path / name
    shutil.copytree(run_dir, out)
    return out


# ------------------------------------------------------------------- one run directory, one writer


def test_second_writer_is_refused_while_the_first_holds_the_lock(tmp_path, capsys):
    run_dir = tmp_path / "busy"
    run_dir.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import fcntl, sys, time
        f = open({str(run_dir / rundir.LOCK_FILE)!r}, "a+")
        fcntl.flock(f, fcntl.LOCK_EX)
        f.write("pid 4242 on somewhere"); f.flush()
        print("locked", flush=True)
        time.sleep(60)
        """)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        assert _train(run_dir) == errors.EXIT_USAGE
        line = _one_error_line(capsys, "is in use by another training")
        assert str(run_dir) in line and "pid 4242" in line
        assert not (run_dir / "config.json").exists() and not (run_dir / "metrics.jsonl").exists()
    finally:
        holder.kill()
        holder.wait()
    # A killed holder leaves no stale lock behind.
    rundir.lock_run_dir(run_dir)
    rundir.unlock_run_dir(run_dir)


@pytest.mark.slow
def test_resume_is_refused_while_the_run_is_being_written(finished, tmp_path, capsys):
    import fcntl

    run_dir = _copy(finished, tmp_path)
    holder = open(run_dir / rundir.LOCK_FILE, "a+")  # flock conflicts between open files in-process too
    fcntl.flock(holder, fcntl.LOCK_EX)
    try:
        before = (run_dir / "metrics.jsonl").read_text()
        assert train_cli.main(["--resume", str(run_dir)]) == errors.EXIT_USAGE
        _one_error_line(capsys, "is in use by another training")
        assert (run_dir / "metrics.jsonl").read_text() == before
    finally:
        holder.close()


def test_default_run_names_are_unique(tmp_path, monkeypatch):
    from mjxnav.config import preset

    monkeypatch.chdir(tmp_path)
    cfg = preset("tiny")
    a = rundir.prepare_run_dir(cfg, "tiny")
    b = rundir.prepare_run_dir(cfg, "tiny")  # same second, same seed: a suffix
    c = rundir.prepare_run_dir(dataclasses.replace(cfg, seed=1), "tiny")
    try:
        assert len({a, b, c}) == 3
        assert "-s0-" in a.name and "-s1-" in c.name
        assert a.parent == b.parent == c.parent == Path("runs") and a.is_dir()
        if b.name.startswith(a.name):  # the same second: a suffix
            assert b.name == a.name + "-2"
    finally:
        for d in (a, b, c):
            rundir.unlock_run_dir(d)


# --------------------------------------------------------------------------- damaged checkpoints


def _damage(path, how):
    data = path.read_bytes()
    if how == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif how == "empty":
        path.write_bytes(b"")
    elif how == "bitflip":
        i = len(data) // 2
        path.write_bytes(data[:i] + bytes([data[i] ^ 0x10]) + data[i + 1:])
    elif how == "random":
        path.write_bytes(np.random.default_rng(0).bytes(len(data)))


@pytest.mark.parametrize("how", ["truncated", "empty", "bitflip", "random"])
def test_damaged_checkpoint_is_detected_with_one_line(finished, tmp_path, how):
    path = tmp_path / "ckpt_000000004.npz"
    shutil.copy(ckpt.list_checkpoints(finished)[-1], path)
    _damage(path, how)
    with pytest.raises(ckpt.CheckpointDamaged) as e:
        meta = ckpt.read_checkpoint_meta(path)
        template = [np.zeros(1)] * meta["num_leaves"]  # shapes differ, but damage shows first
        ckpt.load_checkpoint(path, template)
    msg = str(e.value)
    assert "\n" not in msg and str(path) in msg
    assert "allow_pickle=False" in msg and "trust" not in msg and "pickle.load" not in msg


@pytest.mark.slow
def test_resume_falls_back_to_the_newest_intact_checkpoint(finished, tmp_path, capsys):
    run_dir = _copy(finished, tmp_path)
    newest = ckpt.list_checkpoints(run_dir)[-1]
    with np.load(newest) as z:
        reference = {k: z[k] for k in z.files}
    _damage(newest, "bitflip")
    assert train_cli.main(["--resume", str(run_dir)]) == 0
    err = capsys.readouterr().err
    assert f"checkpoint {newest.name} is damaged" in err and "Traceback" not in err
    assert "resuming from ckpt_000000002.npz" in err
    assert (newest.parent / (newest.name + ".damaged")).is_file()
    # Redone from iteration 2, the run ends exactly where the undamaged one did.
    redone = np.load(ckpt.list_checkpoints(run_dir)[-1])
    for k in (k for k in reference if k.startswith("leaf_")):
        np.testing.assert_array_equal(reference[k], redone[k], err_msg=k)


def test_resume_with_every_checkpoint_damaged_says_so(finished, tmp_path, capsys):
    run_dir = _copy(finished, tmp_path)
    for path in ckpt.list_checkpoints(run_dir):
        _damage(path, "empty")
    assert train_cli.main(["--resume", str(run_dir)]) == errors.EXIT_USAGE
    _one_error_line(capsys, "every checkpoint")


def test_resume_with_a_corrupted_config_json(finished, tmp_path, capsys):
    run_dir = _copy(finished, tmp_path)
    (run_dir / "config.json").write_text('{"config": {"ppo": ')
    assert train_cli.main(["--resume", str(run_dir)]) == errors.EXIT_USAGE
    _one_error_line(capsys, "config.json is damaged")


# -------------------------------------------------- resumed segments: summary, newest policy, Ctrl-C


@pytest.fixture(scope="module")
def extended(tmp_path_factory):
    """A run finished at 512 steps, extended to 1024 with --resume, then extended again to 2048
    and interrupted (Ctrl-C) after one more chunk: policy.json is at 1024 steps, the newest
    checkpoint at 1536. Returns (run_dir, the interrupted resume's exit code and stderr)."""
    run_dir = tmp_path_factory.mktemp("ext") / "run"
    assert _train(run_dir, "--ppo.total-timesteps", str(CHUNK)) == 0
    assert train_cli.main(["--resume", str(run_dir), "--ppo.total-timesteps", str(TINY_STEPS)]) == 0
    summary = json.loads((run_dir / "summary.json").read_text())
    real = ppo.make_train

    def interrupted(config, env, axis_name=None):
        trainer = real(config, env, axis_name)
        calls = []

        def train_chunk(state):
            calls.append(1)
            if len(calls) == 2:
                raise KeyboardInterrupt
            return trainer.train_chunk(state)

        return dataclasses.replace(trainer, train_chunk=train_chunk)

    ppo.make_train = interrupted
    import io
    import contextlib

    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            code = train_cli.main(["--resume", str(run_dir), "--ppo.total-timesteps", str(2 * TINY_STEPS)])
    finally:
        ppo.make_train = real
    return run_dir, summary, code, err.getvalue()


@pytest.mark.slow
def test_summary_accumulates_over_segments(extended):
    run_dir, summary, _, _ = extended
    assert summary["segments"] == 2 and summary["env_steps"] == TINY_STEPS
    for key in ("compile_s", "steps_per_s", "final_train_metrics", "train_wall_s"):
        assert summary[key] is not None, key
    assert summary["compile_s"] > 0 and summary["steps_per_s"] > 0
    records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    # The chunks' records; a segment's final evaluation is a record of its own ("final_eval").
    walls = [r["wall_s"] for r in records if not r.get("final_eval")]
    assert walls == sorted(walls) and len(set(walls)) == len(walls), walls
    assert summary["train_wall_s"] >= walls[1] - 1e-6


def test_ctrl_c_names_the_run_directory(extended):
    run_dir, _, code, err = extended
    assert code == 130
    assert f"--resume {run_dir}" in err and "RUN_DIR" not in err


def test_policy_of_a_run_is_the_newest(extended):
    run_dir, _, _, _ = extended
    assert json.loads((run_dir / "policy.json").read_text())["env_steps"] == TINY_STEPS
    newest = ckpt.list_checkpoints(run_dir)[-1]
    assert ckpt.read_checkpoint_meta(newest)["env_steps"] == TINY_STEPS + CHUNK
    policy = ckpt.load_policy(run_dir)
    assert policy.source == str(newest)
    assert "newer than policy.json" in policy.note and str(newest) in policy.note
    # A finished run's own policy.json is used as before, with nothing to say.
    assert ckpt.load_policy(run_dir / "policy.json").note == ""


# ----------------------------------------------------------------------------- divergence guard


@pytest.mark.slow
def test_exploding_loss_stops_the_run(tmp_path, capsys):
    run_dir = tmp_path / "diverge"
    assert _train(run_dir, "--ppo.learning-rate", "1e3") == errors.EXIT_NAN
    line = _one_error_line(capsys, "training diverged")
    assert "divergence_limit" in line
    assert not (run_dir / "policy.npz").exists()


# ------------------------------------------------------------ bad values: one line, nothing written


@pytest.mark.parametrize("args,needle", [
    (["--env.reward.k-dis", "nan"], "env.reward.k_dis must be a finite number"),
    (["--env.lidar.noise-std-m", "inf"], "env.lidar.noise_std_m must be a finite number"),
    (["--env.physics-dt-s", "0.002"], "env.physics_dt_s must equal the vehicle model's timestep"),
    (["--env.physics-dt-s", "0.002", "--env.control.rate-rate-hz", "500"],
     "env.physics_dt_s must equal the vehicle model's timestep"),
    (["--env.episode-steps", "1000000000000"], "env.episode_steps must be at most"),
    (["--env.episode-steps", "1e12"], "Error parsing --env.episode-steps"),
    (["--ppo.num-envs", "1e12"], "Error parsing --ppo.num-envs"),
    (["--env.no-such-field", "3"], "Unrecognized options: --env.no-such-field"),
    (["--ppo.num-envs", "1000000000000"], "ppo.num_envs must be at most"),
    (["--ppo.num-envs", "100000000"], "ppo.num_envs must be such that a chunk"),
    (["--divergence-limit", "0"], "divergence_limit must be > 0"),
])
def test_bad_values_one_line_and_nothing_written(tmp_path, args, needle, capsys):
    run_dir = tmp_path / "never"
    assert _train(run_dir, *args) == errors.EXIT_USAGE
    line = _one_error_line(capsys, needle)
    assert "total_timesteps" not in line
    assert not run_dir.exists()


def test_unwritable_checkpoint_folder_is_reported_before_training(tmp_path, capsys):
    run_dir = tmp_path / "ro"
    run_dir.mkdir()
    (run_dir / "checkpoints").write_text("a file where the folder should be")
    assert _train(run_dir) == errors.EXIT_USAGE
    _one_error_line(capsys, "checkpoint folder")
    assert not (run_dir / "config.json").exists() and not (run_dir / "metrics.jsonl").exists()


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_checkpoint_folder_on_resume(finished, tmp_path, capsys):
    run_dir = _copy(finished, tmp_path)
    (run_dir / "checkpoints").chmod(0o555)
    try:
        assert train_cli.main(["--resume", str(run_dir)]) == errors.EXIT_USAGE
        _one_error_line(capsys, "checkpoint folder")
    finally:
        (run_dir / "checkpoints").chmod(0o755)


def test_checkpoint_write_failing_mid_run_is_one_line(tmp_path, monkeypatch, capsys):
    def fail(*_args, **_kwargs):
        raise OSError(30, "Read-only file system")

    monkeypatch.setattr(ckpt, "save_checkpoint", fail)
    assert _train(tmp_path / "midrun") == errors.EXIT_USAGE
    _one_error_line(capsys, "cannot write a checkpoint")


# ------------------------------------------------- evaluate, render, arena, bench: the command lines


def _policy_files(finished, tmp_path, how):
    out = tmp_path / "policy"
    out.mkdir()
    for name in (ckpt.POLICY_JSON, ckpt.POLICY_ARRAYS):
        shutil.copy(finished / name, out / name)
    npz, doc = out / ckpt.POLICY_ARRAYS, json.loads((out / ckpt.POLICY_JSON).read_text())
    if how == "truncated":
        npz.write_bytes(npz.read_bytes()[:300])
    elif how == "empty":
        npz.write_bytes(b"")
    elif how == "no_env_config":
        del doc["env_config"]
        (out / ckpt.POLICY_JSON).write_text(json.dumps(doc))
    return out


@pytest.mark.parametrize("how", ["truncated", "empty", "no_env_config"])
def test_unreadable_policy_is_one_line_for_evaluate_and_render(finished, tmp_path, how, capsys):
    from mjxnav.cli import evaluate
    from mjxnav.cli import render as render_cli

    policy = _policy_files(finished, tmp_path, how)
    needle = "env_config" if how == "no_env_config" else "cannot read"
    assert evaluate.main(["--policy", str(policy), "--out", str(tmp_path / "e")]) == 2
    _one_error_line(capsys, needle)
    assert render_cli.main(["--policy", str(policy), "--out", str(tmp_path / "f.png"),
                        "--renderer", "matplotlib"]) == 2
    _one_error_line(capsys, needle)


@pytest.mark.slow
def test_evaluate_default_out_keeps_the_training_evaluation(finished, tmp_path, capsys):
    from mjxnav.cli import evaluate

    run_dir = _copy(finished, tmp_path)
    before = (run_dir / "eval" / "results.json").read_bytes()
    assert evaluate.main(["--policy", str(run_dir), "--scenarios", "6x6", "--trials", "1",
                          "--no-figures"]) == 0
    assert (run_dir / "eval" / "results.json").read_bytes() == before
    assert json.loads((run_dir / "eval-2" / "results.json").read_text())["trials"] == 1
    assert "writing" in capsys.readouterr().err


def test_evaluate_and_render_say_which_policy_they_use(extended, tmp_path, capsys):
    from mjxnav.cli import evaluate
    from mjxnav.cli import render as render_cli

    run_dir = extended[0]
    assert evaluate.main(["--policy", str(run_dir), "--scenarios", "6x6", "--trials", "1",
                          "--no-figures", "--out", str(tmp_path / "e")]) == 0
    doc = json.loads((tmp_path / "e" / "results.json").read_text())
    assert doc["policy"] == str(ckpt.list_checkpoints(run_dir)[-1])
    assert "newer than policy.json" in capsys.readouterr().err
    assert render_cli.main(["--policy", str(run_dir), "--scenario", "6x6", "--out", str(tmp_path / "f.png"),
                        "--renderer", "matplotlib"]) == 0
    assert "newer than policy.json" in capsys.readouterr().err


@pytest.mark.parametrize("argv,needle", [
    (["--jitter-m", "nan"], "--jitter-m must be a finite number"),
    (["--jitter-m", "inf"], "--jitter-m must be a finite number"),
    (["--out", "/proc/mjxnav-eval"], "is not writable"),
])
def test_evaluate_bad_values(finished, argv, needle, capsys):
    from mjxnav.cli import evaluate

    assert evaluate.main(["--policy", str(finished), "--scenarios", "6x6", "--trials", "1", *argv]) == 2
    _one_error_line(capsys, needle)


@pytest.mark.parametrize("argv,needle", [
    (["--fps", "nan"], "--fps must be a finite number"),
    (["--hover-s", "nan"], "--hover-s must be a finite number"),
    (["--out", "/proc/mjxnav-render/f.png"], "not writable"),
])
def test_render_bad_values(finished, argv, needle, capsys):
    from mjxnav.cli import render as render_cli

    assert render_cli.main(["--policy", str(finished), "--renderer", "matplotlib", "--out",
                        "x.png", *argv]) == 2
    _one_error_line(capsys, needle)


def test_explicit_mujoco_renderer_never_falls_back(finished, tmp_path, monkeypatch, capsys):
    from mjxnav.cli import render as render_cli
    from mjxnav.viz import render

    no_gl = lambda: (False, "no GL context (MUJOCO_GL=egl): test")  # noqa: E731
    monkeypatch.setattr(render, "gl_available", no_gl)
    out = tmp_path / "f.png"
    assert render_cli.main(["--policy", str(finished), "--renderer", "mujoco", "--out", str(out)]) == 2
    _one_error_line(capsys, "--renderer mujoco: no GL context")
    assert not out.exists()

    def broken(*args, **kwargs):
        raise RuntimeError("no GL here")
        yield  # pragma: no cover

    monkeypatch.setattr(render, "mujoco_frames", broken)
    import jax

    from mjxnav.sim import arena
    from mjxnav.config import EnvConfig

    layout = jax.tree_util.tree_map(np.asarray, arena.scenario("env2"))
    flight = render.Flight(layout=layout, position=np.ones((3, 3)), quat=np.tile([1.0, 0, 0, 0], (3, 1)),
                           ranges=np.full((3, 417), 5.0), outcome="timeout", reached_step=-1,
                           control_period_s=0.02)
    with pytest.raises(RuntimeError, match="no GL here"):
        render.render(flight, EnvConfig(), out, renderer="mujoco")
    assert not out.exists()


@pytest.mark.parametrize("argv,needle", [
    (["--flight-height-m", "-5"], "--flight-height-m must be in"),
    (["--flight-height-m", "nan"], "--flight-height-m must be in"),
    (["--png", "x.txt"], "--png must name a .png file"),
])
def test_arena_bad_values(tmp_path, argv, needle, capsys):
    from mjxnav.cli import arena as arena_cli

    assert arena_cli.main(["--scenario", "6x6", "--out", str(tmp_path / "a.xml"), *argv]) == 2
    _one_error_line(capsys, needle)
    assert not (tmp_path / "a.xml").exists()


@pytest.mark.parametrize("argv,needle", [
    (["--budget-s", "-5"], "--budget-s must be a finite number"),
    (["--budget-s", "nan"], "--budget-s must be a finite number"),
    (["--out", "/proc/mjxnav-bench"], "is not writable"),
])
def test_bench_bad_values(argv, needle, capsys):
    from benchmarks import bench

    with pytest.raises(SystemExit) as e:
        bench.main(["--quick", "--sections", "env", *argv])
    assert e.value.code == 2
    _one_error_line(capsys, needle)
