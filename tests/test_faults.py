"""Issue 42: no overwritten results, no writes outside the output, no silent wrong answers.

Fault injection: kill -9 at random points of train, sweep and evaluate (subprocesses of the tiny
preset), torn files, concurrent writers, hostile outputs (links, devices, files that are not
ours), hand-edited JSON, sizes that cannot fit, and a full disk where the machine allows one.
After each, either the last result is intact or the command refused with one line, and a resume
gives the same policy bit for bit. The training ones are marked slow."""

import dataclasses
import errno
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from flax import struct

from mjxnav import io_safe, resources
from mjxnav.cli import arena as arena_cli
from mjxnav.cli import evaluate as evaluate_cli
from mjxnav.cli import export as export_cli
from mjxnav.cli import render as render_cli
from mjxnav.cli import sweep as sweep_cli
from mjxnav.cli import train as train_cli
from mjxnav.config import ConfigError, TrainConfig, from_dict, preset, to_dict
from mjxnav.config.base import _hints
from mjxnav.learn import checkpoint as ckpt
from mjxnav.learn.networks import critic_input_size, make_networks
from mjxnav.runs import rundir, training
from mjxnav.task import observation

REPO = Path(__file__).resolve().parents[1]
TINY = preset("tiny")


def _one_error_line(capsys, needle):
    err = capsys.readouterr().err
    lines = [line for line in err.strip().splitlines() if line.startswith("error")]
    assert len(lines) == 1 and needle in lines[0], err
    assert "Traceback" not in err
    return lines[0]


def _random_policy(folder: Path, seed: int, poison: float | None = None) -> Path:
    """A tiny-preset policy on random weights saved as folder/policy.{npz,json}; with `poison`
    (NaN or inf) one weight replaced by it."""
    obs_layout = observation.layout(TINY.env)
    nets = make_networks(obs_layout.size, 2, TINY.ppo, critic_input_size(TINY.env, TINY.ppo), obs_layout)
    params = nets.init(jax.random.PRNGKey(seed))
    if poison is not None:
        leaves, tree = jax.tree_util.tree_flatten(params)
        i = seed % len(leaves)
        flat = np.asarray(leaves[i]).copy().reshape(-1)
        flat[seed % flat.size] = poison
        leaves[i] = flat.reshape(np.shape(leaves[i]))
        params = jax.tree_util.tree_unflatten(tree, leaves)
    ckpt.save_policy(folder, params, TINY, {"env_steps": 0, "seed": seed})
    return folder


@struct.dataclass
class _ParamsFirst:
    """A pytree that flattens like a TrainState's head: params first, then the counters."""

    params: object
    iteration: jax.Array
    env_steps: jax.Array


def _fake_checkpoints(run_dir: Path, seed: int, iterations=(2, 4)) -> None:
    obs_layout = observation.layout(TINY.env)
    nets = make_networks(obs_layout.size, 2, TINY.ppo, critic_input_size(TINY.env, TINY.ppo), obs_layout)
    for it in iterations:
        params = nets.init(jax.random.PRNGKey(seed + it))
        state = _ParamsFirst(params, np.int32(it), np.int32(it * 256))
        ckpt.save_checkpoint(run_dir, state, {"config": to_dict(TINY)}, keep=len(iterations))


def _cli(module: str, *args, timeout=600):
    return subprocess.run([sys.executable, "-m", module, *map(str, args)], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout)


# --------------------------------------------------------------- the shared output helper


def test_atomic_write_refuses_links_folders_devices_and_foreign_files(tmp_path, fresh_seed):
    rng = random.Random(fresh_seed)
    target = tmp_path / "victim.txt"
    payload = bytes(rng.getrandbits(8) for _ in range(64))
    target.write_bytes(payload)
    link = tmp_path / "link.txt"
    link.symlink_to(target)
    fifo = tmp_path / "pipe.png"
    os.mkfifo(fifo)
    (tmp_path / "folder.json").mkdir()
    for bad in (link, fifo, tmp_path / "folder.json", Path("/dev/null")):
        with pytest.raises(io_safe.UnsafeOutput):
            io_safe.atomic_write(bad, b"x")
    with pytest.raises(io_safe.UnsafeOutput, match="not written by this command"):
        io_safe.atomic_write(target, b"x", may_replace=lambda p: False)
    assert target.read_bytes() == payload and not os.path.isfile(fifo) and Path("/dev/null").is_char_device()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["folder.json", "link.txt", "pipe.png", "victim.txt"]


def test_a_failing_write_keeps_the_old_file_and_no_temporary(tmp_path, monkeypatch, fresh_seed):
    """What a full disk does mid-write (ENOSPC at the flush or the fsync)."""
    path = tmp_path / "results.json"
    io_safe.atomic_write_json(path, {"seed": fresh_seed})

    def full(*_args):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(io_safe.os, "fsync", full)
    with pytest.raises(OSError, match="No space"):
        io_safe.atomic_write_json(path, {"seed": -1})
    assert json.loads(path.read_text()) == {"seed": fresh_seed}
    assert [p.name for p in tmp_path.iterdir()] == ["results.json"]


def test_claimed_folders_are_distinct_under_concurrency(tmp_path, fresh_seed):
    """Evaluations started together never share an output folder (case 2)."""
    base = tmp_path / f"eval-{fresh_seed % 97}"
    got, barrier = [], threading.Barrier(8)

    def claim():
        barrier.wait()
        got.append(io_safe.claim_folder(base if i == 1 else base.with_name(f"{base.name}-{i}")
                                        for i in range(1, 100)))

    threads = [threading.Thread(target=claim) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(set(got)) == 8


def test_a_symlinked_lock_is_refused_and_its_target_untouched(tmp_path, capsys):
    """Case 5: a link at RUN/.lock must not truncate or write what it points to."""
    victim = tmp_path / "precious.txt"
    victim.write_text("keep me\n")
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / rundir.LOCK_FILE).symlink_to(victim)
    with pytest.raises(ValueError, match="symbolic link"):
        rundir.lock_run_dir(run_dir)
    assert victim.read_text() == "keep me\n"
    hard = run_dir / "hard"
    hard.mkdir()
    os.link(victim, hard / rundir.LOCK_FILE)
    with pytest.raises(ValueError, match="hard link"):
        rundir.lock_run_dir(hard)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / rundir.LOCK_FILE).write_text("somebody's notes\n")
    with pytest.raises(ValueError, match="other than an mjxnav lock"):
        rundir.lock_run_dir(foreign)
    assert victim.read_text() == "keep me\n"
    assert (foreign / rundir.LOCK_FILE).read_text() == "somebody's notes\n"


# ------------------------------------------------------------------------ policy loading


@pytest.mark.parametrize("poison", [np.nan, np.inf, -np.inf])
def test_non_finite_weights_are_refused_on_every_load(tmp_path, fresh_seed, poison, capsys):
    """Case 8: load_policy, evaluate and export say so in one line."""
    folder = _random_policy(tmp_path / "bad", fresh_seed, poison)
    with pytest.raises(ckpt.NonFiniteWeights, match="NaN or inf"):
        ckpt.load_policy(folder)
    assert evaluate_cli.main(["--policy", str(folder), "--trials", "1", "--scenarios", "6x6"]) == 2
    _one_error_line(capsys, "NaN or inf")
    assert export_cli.main(["--policy", str(folder)]) == 2
    _one_error_line(capsys, "NaN or inf")
    assert not (folder / "policy.onnx").exists() and not (folder / "eval").exists()


def test_a_checkpoint_that_vanishes_is_passed_over(tmp_path, fresh_seed, monkeypatch):
    """Case 10: a training rotating its checkpoints while evaluate reads the newest."""
    run_dir = tmp_path / "running"
    _fake_checkpoints(run_dir, fresh_seed)
    newest = ckpt.list_checkpoints(run_dir)[-1]
    real = ckpt._read_npz

    def rotating(path):
        if path == newest and path.exists():
            path.unlink()  # the training's rotation got there first
        return real(path)

    monkeypatch.setattr(ckpt, "_read_npz", rotating)
    policy = ckpt.load_policy(run_dir)
    assert policy.source.endswith("ckpt_000000002.npz")


def test_a_folder_named_like_a_checkpoint_is_skipped(tmp_path, fresh_seed):
    run_dir = tmp_path / "run"
    _fake_checkpoints(run_dir, fresh_seed, iterations=(2,))
    (run_dir / ckpt.CHECKPOINT_DIR / "ckpt_000000009.npz").mkdir()
    assert [p.name for p in ckpt.list_checkpoints(run_dir)] == ["ckpt_000000002.npz"]
    assert ckpt.load_policy(run_dir).source.endswith("ckpt_000000002.npz")


# ---------------------------------------------------------------------- hand-edited JSON


def _int_fields(cls, prefix=""):
    """Dotted names of every field typed int, nested configs included."""
    out = []
    for name, kind in _hints(cls).items():
        if kind is int:
            out.append(prefix + name)
        elif dataclasses.is_dataclass(kind):
            out.extend(_int_fields(kind, f"{prefix}{name}."))
    return out


def _set(doc, dotted, value):
    *head, last = dotted.split(".")
    for k in head:
        doc = doc[k]
    doc[last] = value


def test_wrong_types_in_a_config_are_one_line(fresh_seed):
    """Case 13: wherever the schema says int, a string, a float, a bool or a list is refused."""
    rng = random.Random(fresh_seed)
    fields = _int_fields(TrainConfig)
    for dotted in rng.sample(fields, 6):
        for wrong in ("3", 2.5, True, [1], None, {"a": 1}):
            doc = to_dict(TINY)
            _set(doc, dotted, wrong)
            with pytest.raises(ConfigError) as e:
                from_dict(TrainConfig, doc)
            assert dotted.split(".")[-1] in str(e.value) and "\n" not in str(e.value)
    doc = to_dict(TINY)
    doc["env"]["goal_radius_m"] = float("nan")
    with pytest.raises(ConfigError, match="finite"):
        from_dict(TrainConfig, doc)
    assert from_dict(TrainConfig, to_dict(TINY)) == TINY


@pytest.mark.parametrize("how", ["deep", "nan", "wrong-type", "not-an-object"])
def test_a_hand_edited_config_json_is_one_line_on_resume(tmp_path, how, capsys):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    doc = {"config": to_dict(TINY), "preset": "tiny"}
    text = {"deep": "[" * 100_000 + "]" * 100_000,
            "nan": re.sub(r'"goal_radius_m": [0-9.e+-]+', '"goal_radius_m": NaN', json.dumps(doc)),
            "wrong-type": re.sub(r'"num_envs": (\d+)', r'"num_envs": "\1"', json.dumps(doc)),
            "not-an-object": "[1, 2]"}[how]
    assert text != json.dumps(doc)
    (run_dir / "config.json").write_text(text)
    before = sorted(p.name for p in run_dir.iterdir())
    assert train_cli.main(["--resume", str(run_dir)]) == 2
    _one_error_line(capsys, "config.json")
    assert sorted(p.name for p in run_dir.iterdir()) == before


def test_a_hand_edited_policy_json_is_one_line(tmp_path, fresh_seed, capsys):
    folder = _random_policy(tmp_path / "p", fresh_seed)
    doc = json.loads((folder / "policy.json").read_text())
    doc["ppo_config"]["hidden_sizes"] = ["64", 64]
    (folder / "policy.json").write_text(json.dumps(doc))
    assert export_cli.main(["--policy", str(folder)]) == 2
    _one_error_line(capsys, "hidden_sizes")
    (folder / "policy.json").write_text('{"a":' * 5000 + "1" + "}" * 5000)
    assert export_cli.main(["--policy", str(folder)]) == 2
    _one_error_line(capsys, "nests too deeply")


def test_torn_metrics_lines_are_dropped(tmp_path, fresh_seed):
    """Case 12: a partial, garbage or non-object last line (kill -9, full disk)."""
    rng = random.Random(fresh_seed)
    path = tmp_path / "metrics.jsonl"
    good = [json.dumps({"iteration": i, "env_steps": 256 * i}) for i in (2, 4, 6)]
    full = json.dumps({"iteration": 8, "env_steps": 2048})
    for torn in (full[: rng.randrange(1, len(full))], "[1, 2]", "null", "\x00\xff garbage",
                 '{"iteration": "8"}'):
        path.write_bytes(("\n".join([*good, torn]) + "\n").encode("utf-8", "surrogateescape"))
        kept, dropped = training._records_up_to(path, 4)
        assert kept == good[:2] and dropped == 1


# ---------------------------------------------------------------------- outputs of the CLIs


def test_export_refuses_what_it_did_not_write(tmp_path, fresh_seed, capsys):
    """Cases 4 and 6: never the policy, a file of another kind, a link or a device."""
    pytest.importorskip("onnx")
    folder = _random_policy(tmp_path / "p", fresh_seed)
    npz = (folder / "policy.npz").read_bytes()
    notes = folder / "notes.onnx"
    notes.write_text("mine")
    os.mkfifo(folder / "fifo.onnx")
    for out, needle in ((folder / "policy.npz", ".onnx"), ("/dev/full", ".onnx"),
                        (notes, "not written by this command"), (folder / "fifo.onnx", "special file")):
        assert export_cli.main(["--policy", str(folder), "--out", str(out)]) == 2
        _one_error_line(capsys, needle)
    assert (folder / "policy.npz").read_bytes() == npz and notes.read_text() == "mine"
    assert export_cli.main(["--policy", str(folder)]) == 0  # an earlier export may be replaced
    assert export_cli.main(["--policy", str(folder)]) == 0
    assert Path("/dev/full").is_char_device()


def test_arena_and_render_refuse_special_outputs_and_bad_seeds(tmp_path, fresh_seed, capsys):
    fifo = tmp_path / "pipe.png"
    os.mkfifo(fifo)
    assert arena_cli.main(["--scenario", "6x6", "--png", str(fifo)]) == 2
    _one_error_line(capsys, "special file")
    for seed in (-1 - fresh_seed % 100, 2**31 + fresh_seed % 100):
        assert arena_cli.main(["--scenario", "6x6", "--seed", str(seed), "--out", str(tmp_path / "a.xml")]) == 2
        _one_error_line(capsys, "--seed must be in [0, 2**31)")
    policy = _random_policy(tmp_path / "p", fresh_seed)
    assert render_cli.main(["--policy", str(policy), "--out", str(fifo), "--renderer", "matplotlib"]) == 2
    _one_error_line(capsys, "special file")
    assert render_cli.main(["--policy", str(policy), "--seed", "-1", "--out", str(tmp_path / "r.png")]) == 2
    _one_error_line(capsys, "--seed")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p", "pipe.png"]


def test_a_full_disk_leaves_no_truncated_png(tmp_path, monkeypatch, capsys):
    """Case 7, simulated: the PNG writer fails mid-file; nothing is left behind."""
    out = tmp_path / "arena.png"

    def full(self, fname, *args, **kwargs):
        Path(fname).write_bytes(b"\x89PNG\r\n")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr("matplotlib.figure.Figure.savefig", full)
    assert arena_cli.main(["--scenario", "6x6", "--png", str(out)]) == 2
    _one_error_line(capsys, "No space")
    assert list(tmp_path.iterdir()) == []


def test_a_real_full_disk_if_the_machine_allows(tmp_path, capsys):
    """Case 7 on a real full file system: a 1 MiB tmpfs (needs mount rights; skipped otherwise)."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)],
                          capture_output=True)
    if done.returncode:
        pytest.skip("cannot mount a small tmpfs here")
    try:
        (mnt / "filler").write_bytes(b"\0" * (1024 * 1024 - 8192))
        with pytest.raises(OSError):
            io_safe.atomic_write(mnt / "big.bin", b"\1" * (1 << 20))
        assert arena_cli.main(["--scenario", "6x6", "--png", str(mnt / "a.png")]) == 2
        _one_error_line(capsys, "")
        assert sorted(p.name for p in mnt.iterdir()) == ["filler"]
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)


def test_logger_close_is_quiet_after_a_failing_tensorboard(tmp_path, monkeypatch):
    logger = training.Logger(tmp_path, None)
    logger.log({"iteration": 1, "env_steps": 256, "episode/return": 1.0})
    writers = list(logger.tb.all_writers.values())

    def full(*_args, **_kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    for w in writers:
        monkeypatch.setattr(w, "flush", full)
    logger.close(quiet=True)  # no exception, and tensorboardX's atexit close is disarmed
    assert all(w.event_writer._closed for w in writers)


def test_sizes_beyond_memory_are_refused_with_the_estimate(tmp_path, fresh_seed, capsys):
    """Case 14: --trials and render --trial far beyond memory, before anything is allocated."""
    policy = _random_policy(tmp_path / "p", fresh_seed)
    huge = 2**30 + fresh_seed % 1000
    assert evaluate_cli.main(["--policy", str(policy), "--trials", str(huge), "--scenarios", "6x6"]) == 2
    line = _one_error_line(capsys, f"--trials {huge} needs about")
    assert "GiB" in line and "free" in line
    assert render_cli.main(["--policy", str(policy), "--trial", str(huge), "--renderer", "matplotlib",
                            "--out", str(tmp_path / "r.png")]) == 2
    _one_error_line(capsys, f"--trial {huge} needs about")
    assert sorted(p.name for p in (tmp_path / "p").iterdir()) == ["policy.json", "policy.npz"]
    assert resources.host_available_bytes() > 0
    with pytest.raises(resources.TooLarge):
        resources.check_fits(float(2**62), "everything")


def test_evaluate_refuses_bad_seeds_and_counts(tmp_path, fresh_seed, capsys):
    """Case 15."""
    policy = _random_policy(tmp_path / "p", fresh_seed)
    for argv, needle in ((["--seed", "-1"], "--seed must be in [0, 2**31)"),
                         (["--seed", str(2**31)], "--seed must be in [0, 2**31)"),
                         (["--trials", "0"], "--trials must be a whole number in [1,")):
        assert evaluate_cli.main(["--policy", str(policy), "--scenarios", "6x6", *argv]) == 2
        _one_error_line(capsys, needle)
    assert not (tmp_path / "p" / "eval").exists()


def test_pool_evaluations_refuses_impossible_results(tmp_path, fresh_seed, capsys):
    from experiments import pool_evaluations

    rng = random.Random(fresh_seed)
    for i, bad in enumerate(({"success_rate": 1.5}, {"success_rate": -0.1}, {"trials": 0},
                             {"trials": "10"}, {"success_rate": 0.33333})):
        folder = tmp_path / f"r{i}"
        folder.mkdir()
        n = 10
        k = rng.randrange(n + 1)
        result = {"trials": n, "success_rate": k / n, "collision_rate": (n - k) / n, "timeout_rate": 0.0,
                  **bad}
        (folder / "results.json").write_text(json.dumps({"scenarios": {"6x6": result}, "seed": 0}))
        ok = tmp_path / "ok"
        if not ok.exists():
            ok.mkdir()
            (ok / "results.json").write_text(json.dumps({"scenarios": {"6x6": {
                "trials": n, "success_rate": 0.5, "collision_rate": 0.5, "timeout_rate": 0.0}}, "seed": 0}))
        assert pool_evaluations.main(["--scenario", "6x6", "--out", str(tmp_path / "out"),
                                      f"ref={ok}", f"x={folder}"]) == 2
        _one_error_line(capsys, "is not an evaluation")
    assert not (tmp_path / "out").exists()


def test_gym_names_the_expected_shape_and_key(fresh_seed):
    """Case 16."""
    from mjxnav.deploy.gym import NavGymEnv, NavVectorEnv

    cfg = dataclasses.replace(TINY.env, backend="rigid")
    env = NavGymEnv(cfg)
    env.reset(seed=fresh_seed)
    for bad in (np.zeros(3), np.zeros((1, 2)), 0.5, "up"):
        with pytest.raises(ValueError, match=r"\(2,\)"):
            env.step(bad)
    with pytest.raises(ValueError, match="only the key 'layout'"):
        env.reset(options={"layuot": None})
    with pytest.raises(ValueError, match="must be a mjxnav Layout"):
        env.reset(options={"layout": {"start": [0, 0]}})
    venv = NavVectorEnv(3, cfg)
    venv.reset(seed=fresh_seed)
    with pytest.raises(ValueError, match=r"\(3, 2\)"):
        venv.step(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="takes no options"):
        venv.reset(options={"layout": None})


# --------------------------------------------------------------------- locks and refusals


def test_an_evaluation_out_is_refused_while_held_or_holding_results(tmp_path, fresh_seed, capsys):
    """Case 3: a second evaluation with the same --out."""
    policy = _random_policy(tmp_path / "p", fresh_seed)
    out = tmp_path / "same"
    out.mkdir()
    io_safe.lock_folder(out)  # a running evaluation
    try:
        assert evaluate_cli.main(["--policy", str(policy), "--scenarios", "6x6", "--trials", "1",
                                  "--out", str(out)]) == 2
        _one_error_line(capsys, "being written by another evaluation")
    finally:
        io_safe.unlock_folder(out)
    (out / "results.json").write_text("{}")
    assert evaluate_cli.main(["--policy", str(policy), "--scenarios", "6x6", "--trials", "1",
                              "--out", str(out)]) == 2
    _one_error_line(capsys, "already holds results")
    assert (out / "results.json").read_text() == "{}"


def test_a_sweep_is_refused_in_a_locked_folder(tmp_path, capsys):
    """Case 11: the same lock as train."""
    out = tmp_path / "sweep"
    out.mkdir()
    io_safe.lock_folder(out)
    try:
        assert sweep_cli.main(["--preset", "tiny", "--seeds", "1", "--out", str(out)]) == 2
        _one_error_line(capsys, "in use by another sweep")
    finally:
        io_safe.unlock_folder(out)
    assert sorted(p.name for p in out.iterdir()) == [".lock"]


# ----------------------------------------------------------------- kill -9 and resume (slow)


def _train_args(run_dir, *extra):
    return ["-m", "mjxnav.train", "--preset", "tiny", "--run-dir", str(run_dir), "--eval-trials", "2",
            "--no-progress", *extra]


def _kill_at_random(args, seed: int, low_s: float, high_s: float) -> int:
    proc = subprocess.Popen([sys.executable, *args], cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    time.sleep(random.Random(seed).uniform(low_s, high_s))
    proc.send_signal(signal.SIGKILL)
    return proc.wait()


def _params(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("faults") / "reference"
    done = subprocess.run([sys.executable, *_train_args(run_dir)], cwd=REPO, capture_output=True,
                          text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    return run_dir


@pytest.mark.slow
def test_train_killed_at_a_random_point_resumes_to_the_same_policy(reference_run, tmp_path, fresh_seed):
    run_dir = tmp_path / "killed"
    _kill_at_random(_train_args(run_dir), fresh_seed, 5.0, 40.0)
    if (run_dir / "policy.json").exists():  # it finished before the kill: nothing to resume
        pass
    elif (run_dir / "config.json").exists() and ckpt.list_checkpoints(run_dir):
        metrics = run_dir / "metrics.jsonl"
        if metrics.exists():  # and a torn last line, as kill -9 mid-write leaves one
            with metrics.open("a") as f:
                f.write('{"iteration": 9, "env_st')
        done = _cli("mjxnav.train", "--resume", run_dir, "--no-progress")
        assert done.returncode == 0, done.stderr
        assert "Traceback" not in done.stderr
    else:  # killed before its first checkpoint (or before it made the folder): start again
        shutil.rmtree(run_dir, ignore_errors=True)
        assert subprocess.run([sys.executable, *_train_args(run_dir)], cwd=REPO,
                              capture_output=True).returncode == 0
    want, got = _params(reference_run / "policy.npz"), _params(run_dir / "policy.npz")
    assert want.keys() == got.keys()
    for k in want:
        np.testing.assert_array_equal(want[k], got[k], err_msg=k)


@pytest.mark.slow
def test_resume_budget_is_recorded_and_one_below_the_done_steps_refused(reference_run, tmp_path, capsys):
    """Case 9, and case 1: the final evaluation of a resumed run never replaces an eval/ it did
    not write; and the rounding of total_timesteps is said."""
    run_dir = tmp_path / "extended"
    shutil.copytree(reference_run, run_dir)
    (run_dir / rundir.LOCK_FILE).unlink()
    config_before = (run_dir / "config.json").read_text()
    assert train_cli.main(["--resume", str(run_dir), "--ppo.total-timesteps", "256"]) == 2
    _one_error_line(capsys, "is below the 1,024 env steps")
    assert (run_dir / "config.json").read_text() == config_before
    eval_before = (run_dir / "eval" / "results.json").read_text()
    # Extend by one chunk, kill it, resume without the flag: it ends at the new budget.
    _kill_at_random(["-m", "mjxnav.train", "--resume", str(run_dir), "--ppo.total-timesteps", "1500",
                     "--no-progress"], 0, 4.0, 4.5)
    saved = json.loads((run_dir / "config.json").read_text())
    if saved["config"]["ppo"]["total_timesteps"] == 1500:
        done = _cli("mjxnav.train", "--resume", run_dir, "--no-progress")
    else:  # killed before it recorded the budget: give it again
        done = _cli("mjxnav.train", "--resume", run_dir, "--ppo.total-timesteps", "1500", "--no-progress")
    assert done.returncode == 0, done.stderr
    assert "rounded up to 1,536" in done.stderr
    assert json.loads((run_dir / "policy.json").read_text())["env_steps"] == 1536
    assert (run_dir / "eval" / "results.json").read_text() == eval_before
    assert (run_dir / "eval-2" / "results.json").exists()


@pytest.mark.slow
def test_evaluate_killed_leaves_no_half_result_and_a_rerun_claims_a_fresh_folder(reference_run, tmp_path,
                                                                                fresh_seed):
    run_dir = tmp_path / "run"
    shutil.copytree(reference_run, run_dir)
    args = ["-m", "mjxnav.evaluate", "--policy", str(run_dir), "--scenarios", "6x6", "--trials", "2",
            "--no-figures"]
    _kill_at_random(args, fresh_seed, 2.0, 15.0)
    for folder in run_dir.glob("eval*"):
        if (folder / "results.json").exists():
            json.loads((folder / "results.json").read_text())  # whole, never torn
    done = _cli(*args[1:2], *args[2:])
    assert done.returncode == 0, done.stderr
    written = Path(done.stdout.strip().splitlines()[-1].removeprefix("wrote "))
    assert written.parent.name.startswith("eval-") and written.exists()


@pytest.mark.slow
def test_sweep_killed_then_resumed_while_another_holds_it(tmp_path, fresh_seed):
    out = tmp_path / "sweep"
    args = ["-m", "mjxnav.sweep", "--preset", "tiny", "--seeds", "2", "--eval-trials", "2",
            "--out", str(out)]
    _kill_at_random(args, fresh_seed, 5.0, 30.0)
    if not (out / "config.json").exists():
        pytest.skip("killed before the sweep wrote its config")
    if (out / "results.json").exists():
        pytest.skip("the sweep finished before the kill")
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from mjxnav import io_safe; "
                               f"io_safe.lock_folder({str(out)!r}); print('held', flush=True); time.sleep(60)"],
                              cwd=REPO, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        refused = _cli("mjxnav.sweep", "--resume", out)
        assert refused.returncode == 2 and "in use by another sweep" in refused.stderr
        assert "Traceback" not in refused.stderr
    finally:
        holder.kill()
        holder.wait()
    done = _cli("mjxnav.sweep", "--resume", out)
    assert done.returncode == 0, done.stderr
    assert json.loads((out / "results.json").read_text())
