"""`python -m benchmarks.bench`: a --quick run's JSON shape and values, the brax shim, the harness.

No timing assertions: only that the numbers exist, are finite and positive, and that the
harness threads its carry through every call it times.
"""

import dataclasses
import json
import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import bench, brax_compat, harness, report, training
from mjxnav.learn import checkpoint as ckpt
from mjxnav.config import ConfigError


def _positive(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0


def _run(out, *args):
    code = bench.main(["--quick", "--backends", "rigid", "--presets", "paper", "--out", str(out),
                       *args])
    files = sorted(out.glob("*.json"))
    assert len(files) == 1, files
    return code, files[0], json.loads(files[0].read_text())


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    return _run(out, "--sections", "env,ppo", "--num-envs", "16", "--tag", "test")


@pytest.mark.slow
def test_run_writes_complete_results(quick_run):
    code, path, data = quick_run
    assert code == 0
    assert re.fullmatch(r"\d{4}-\d{2}-\d{2}_cpu_test\.json", path.name)
    assert path.with_suffix(".md").is_file()
    assert data["status"] == "complete" and data["schema"] == report.SCHEMA
    assert data["errors"] == {}
    assert set(data["sections"]) == {"env", "ppo"}
    packages = {"jax", "jaxlib", "mujoco", "mujoco-mjx", "brax", "flax", "optax"}
    assert packages <= set(data["versions"])
    machine = data["machine"]
    assert machine["backend"] == "cpu" and machine["device_count"] >= 1
    assert machine["cpu_count"] >= 1 and machine["hostname"]
    assert data["settings"]["quick"] is True and data["settings"]["backends"] == ["rigid"]


def test_env_section_records(quick_run):
    env = quick_run[2]["sections"]["env"]
    assert env["config"]["rigid"]["scenario"] == "random"
    (point,) = env["points"]
    assert point["backend"] == "rigid" and point["num_envs"] == 16 and point["status"] == "ok"
    for key in ("env_steps_per_s", "env_steps_per_s_min", "env_steps_per_s_max", "ms_per_step",
                "compile_s", "reset_s", "compiled_bytes_per_env"):
        assert _positive(point[key]), key
    assert point["env_steps_per_s_min"] <= point["env_steps_per_s"] <= point["env_steps_per_s_max"]
    assert len(point["step_s_all"]) == 3 and all(map(_positive, point["step_s_all"]))
    assert point["peak_bytes_per_env"] is None  # the CPU keeps no allocator statistics


def test_ppo_section_records(quick_run):
    record = quick_run[2]["sections"]["ppo"]["presets"]["paper"]
    assert record["status"] == "ok"
    assert record["overrides"]["ppo.num_envs"] == 16
    assert record["overrides"]["env.backend"] == "rigid"
    assert record["config"]["ppo"]["num_envs"] == 16
    assert record["steps_per_chunk"] == 16 * 8
    for key in ("steps_per_s", "first_chunk_s", "chunk_s_median", "init_s"):
        assert _positive(record[key]), key
    assert record["nan_iterations"] == 0


def test_markdown_matches_json(quick_run):
    _, path, data = quick_run
    text = path.with_suffix(".md").read_text()
    assert text == report.render_markdown(data)
    assert "## Env steps/s" in text and "## PPO training steps/s" in text
    assert "| rigid | 16 |" in text and "| paper | 16 | 8 | rigid |" in text


@pytest.mark.slow
def test_brax_section(tmp_path):
    """brax's PPO beside mjxnav's on the `gpu` preset, whose privileged critic and min-pool
    encoder brax lacks: both run the matched config (critic off, MLP encoder, recorded), so the
    ratio compares the same networks."""
    code, _, data = _run(tmp_path, "--presets", "gpu", "--sections", "ppo,brax")
    assert code == 0, data["errors"]
    assert data["sections"]["ppo"]["presets"]["gpu"]["config"]["ppo"]["privileged_critic"] is True
    record = data["sections"]["brax"]["presets"]["gpu"]
    assert record["status"] == "ok" and record["overrides"]["ppo.privileged_critic"] is False
    assert record["overrides"]["ppo.lidar_encoder"] == "mlp"
    for key in ("steps_per_s", "steps_per_s_host", "first_epoch_s", "epoch_s_median"):
        assert _positive(record[key]), key
    assert record["env_steps_done"] == 3 * record["steps_per_epoch"]
    settings = record["matched_settings"]
    assert settings["batch_size"] * settings["num_minibatches"] == settings["num_envs"] == 16
    assert settings["run_evals"] is False and settings["save_checkpoint_path"] is None
    matched = record["mjxnav_matched"]
    assert matched["status"] == "ok" and record["mjxnav_steps_per_s"] == matched["steps_per_s"]
    assert record["ratio_mjxnav_over_brax"] == pytest.approx(matched["steps_per_s"] / record["steps_per_s"])


@pytest.mark.slow
def test_members_section_records(tmp_path):
    """N members x E envs against one run of N * E envs: both timed, the ratio is theirs, the
    markdown row shows it."""
    code, path, data = _run(tmp_path, "--sections", "members", "--member-splits", "2x8")
    assert code == 0 and data["errors"] == {}
    m = data["sections"]["members"]
    assert m["preset"] == "paper" and len(m["points"]) == 1
    p = m["points"][0]
    assert p["status"] == "ok" and (p["members"], p["envs_per_member"]) == (2, 8)
    assert p["members_steps_per_s"] > 0 and p["single_steps_per_s"] > 0
    assert p["ratio_members_over_single"] == pytest.approx(p["members_steps_per_s"] / p["single_steps_per_s"])
    assert p["samples_per_minibatch"]["single"] == 2 * p["samples_per_minibatch"]["member"]
    md = path.with_suffix(".md").read_text()
    assert "| 2 | 8 | 16 |" in md and f"{p['ratio_members_over_single']:.2f}" in md


@pytest.mark.slow
def test_encoders_section_records(tmp_path):
    """The conv, min-pool and convpool encoders against the MLP: each timed with its own
    config, the ratios are theirs, the markdown shows every row and every ratio."""
    code, path, data = _run(tmp_path, "--sections", "encoders")
    assert code == 0 and data["errors"] == {}
    e = data["sections"]["encoders"]
    assert set(e["encoders"]) == {"mlp", "conv", "minpool", "convpool"}
    mlp = e["encoders"]["mlp"]
    md = path.with_suffix(".md").read_text()
    for name in ("conv", "minpool", "convpool"):
        other = e["encoders"][name]
        assert mlp["status"] == other["status"] == "ok"
        assert other["config"]["ppo"]["lidar_encoder"] == name
        assert e[f"ratio_{name}_over_mlp"] == pytest.approx(other["steps_per_s"] / mlp["steps_per_s"])
        assert f"{name} / mlp: {e[f'ratio_{name}_over_mlp']:.2f}" in md
    assert mlp["config"]["ppo"]["lidar_encoder"] == "mlp"
    assert "| conv | channels (16, 32)" in md and "| minpool | sectors of 9 beams" in md
    assert "| convpool | sectors of 9 beams; channels (16, 32)" in md


def test_member_splits_flag_is_checked(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        bench.parse_args(["--member-splits", "4x"])
    assert e.value.code == 2 and "NxE pairs" in capsys.readouterr().err


def test_budget_skips_points_and_keeps_the_shape(tmp_path, capsys):
    code, _, data = _run(tmp_path, "--budget-s", "0.001")
    assert code == 0 and data["status"] == "complete" and data["errors"] == {}
    assert set(data["sections"]) == set(bench.DEFAULT_SECTIONS)
    statuses = {r["status"] for r in data["sections"]["env"]["points"]}
    statuses |= {r["status"] for r in data["sections"]["stages"]["stages"].values()}
    statuses |= {r["status"] for r in data["sections"]["ppo"]["presets"].values()}
    statuses |= {r["status"] for r in data["sections"]["brax"]["presets"].values()}
    statuses |= {r["status"] for r in data["sections"]["members"]["points"]}
    statuses |= {r["status"] for r in data["sections"]["encoders"]["encoders"].values()}
    statuses |= {r["status"] for r in data["sections"]["scaling"]["lidar"]}
    statuses |= {r["status"] for r in data["sections"]["scaling"]["env_step"]}
    assert statuses <= {"skipped", "not applicable"}
    assert report.points_with_status(data, "skipped")
    assert "points skipped" in capsys.readouterr().out


# ------------------------------------------------------------------------------ pieces


def test_time_scan_threads_the_carry():
    timing, carry = harness.time_scan(lambda c, x: c + x, jnp.zeros(3), jnp.ones((4, 3)), steps=4,
                                    repeats=3)
    # Two warm-up calls and 3 repeats of one call each, 4 steps per call.
    np.testing.assert_array_equal(carry, np.full(3, 4 * (2 + 3)))
    assert timing["calls_per_repeat"] == 1 and timing["scan_steps"] == 4
    assert len(timing["step_s_all"]) == 3
    assert timing["step_s_min"] <= timing["step_s_median"] <= timing["step_s_max"]
    assert _positive(timing["compile_s"])


def test_device_put_replicated_shim():
    original = jax.__dict__.get("device_put_replicated")
    tree = {"a": jnp.arange(3.0), "b": (jnp.ones((2, 2), jnp.int32), 5)}
    devices = jax.local_devices()
    with brax_compat.device_put_replicated_shim(force=True) as installed:
        assert installed
        assert jax.device_put_replicated is brax_compat.replicate_to_devices
        out = jax.device_put_replicated(tree, devices)
        doubled = jax.pmap(lambda t: jax.tree.map(lambda x: 2 * x, t))(out)
    assert jax.__dict__.get("device_put_replicated") is original
    n = len(devices)
    np.testing.assert_array_equal(out["a"], np.tile(np.arange(3.0), (n, 1)))
    assert out["b"][0].shape == (n, 2, 2) and out["b"][0].dtype == jnp.int32
    np.testing.assert_array_equal(out["b"][1], np.full(n, 5))
    np.testing.assert_array_equal(doubled["a"][0], 2 * np.arange(3.0))


def test_training_configs_and_brax_kwargs_match():
    settings = harness.default_settings("cpu", quick=True)
    configs = {name: (cfg, over) for name, cfg, over in training.training_configs(
        settings, brax_matched=True)}
    assert set(configs) == {"gpu", "paper"}
    cfg, over = configs["gpu"]
    assert cfg.ppo.num_envs == 16 and over["ppo.num_envs"] == 16 and "env.backend" not in over
    kwargs = training.brax_train_kwargs(cfg, epochs=3)
    assert kwargs["batch_size"] * kwargs["num_minibatches"] == cfg.ppo.num_envs
    assert kwargs["num_updates_per_batch"] == cfg.ppo.num_epochs
    assert kwargs["num_timesteps"] == 3 * cfg.ppo.num_envs * cfg.ppo.unroll_length
    assert kwargs["num_evals"] == 4 and kwargs["run_evals"] is False
    conv = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, lidar_encoder="conv"))
    with pytest.raises(ConfigError, match="ppo.lidar_encoder must be mlp for brax's matched run"):
        training.brax_train_kwargs(conv, epochs=3)
    full = {name: cfg for name, cfg, _ in training.training_configs(
        harness.default_settings("gpu"))}
    assert full["gpu"].ppo.num_envs == 4096  # no override on an accelerator
    assert full["gpu"].ppo.privileged_critic  # the preset as it is
    with pytest.raises(ConfigError, match="ppo.privileged_critic must be false"):
        training.brax_train_kwargs(full["gpu"], epochs=3)
    matched = {name: (cfg, over) for name, cfg, over in training.training_configs(
        harness.default_settings("gpu"), brax_matched=True)}
    cfg, over = matched["gpu"]
    assert over == {"ppo.privileged_critic": False, "ppo.lidar_encoder": "mlp"}
    assert not cfg.ppo.privileged_critic and cfg.ppo.lidar_encoder == "mlp"
    assert matched["paper"][1] == {}
    assert training.brax_train_kwargs(cfg, epochs=3)["num_envs"] == 4096


def test_helpers():
    assert report.device_slug("NVIDIA H100 80GB HBM3", "gpu") == "h100"
    assert report.device_slug("NVIDIA H200", "gpu") == "h200"
    assert report.device_slug("NVIDIA A100-SXM4-80GB", "gpu") == "a100"
    assert report.device_slug("cpu", "cpu") == "cpu"
    assert harness.is_out_of_memory(RuntimeError("RESOURCE_EXHAUSTED: Out of memory allocating"))
    assert not harness.is_out_of_memory(ValueError("shapes do not match"))
    assert ckpt.jsonable({"a": float("nan"), "b": [np.float32(2.0), np.int64(3)]}) == {
        "a": None, "b": [2.0, 3]}
    clock = harness.Clock(100.0, ("env", "ppo"))
    assert clock.start("env") == pytest.approx(100.0 * 3 / 5, rel=0.01)
    assert not clock.late()


def test_cli_rejects_bad_input():
    for argv in (["--sections", "env,nope"], ["--backends", "warp"], ["--repeats", "0"],
                 ["--num-envs", "0"], ["--tag", "a/b"]):
        with pytest.raises(SystemExit):
            bench.parse_args(argv)
    args = bench.parse_args(["--num-envs", "8,16", "--sections", "env", "--quick"])
    settings = bench.settings_from_args(args)
    assert settings.sweep_num_envs == (8, 16) and settings.quick


@pytest.mark.slow
def test_dynamic_section_records_both_draws(tmp_path):
    """The dynamic section: random, the gpu mix and dynamic under layout_draw step and rollout,
    refresh every unroll_length steps, and the dynamic / random ratio per draw."""
    code, path, data = _run(tmp_path, "--sections", "dynamic", "--num-envs", "4")
    assert code == 0
    section = data["sections"]["dynamic"]
    assert section["unroll_length"] == 32
    points = section["points"]
    assert [p["layout_draw"] for p in points] == ["step", "rollout"]
    for p in points:
        assert p["status"] == "ok"
        for level in ("random", "mix", "dynamic"):
            assert _positive(p[level]["env_steps_per_s"]) and p[level]["scan_steps"] == 32
        assert _positive(p["ratio_dynamic_over_random"])
    text = path.with_suffix(".md").read_text()
    assert text == report.render_markdown(data) and "| rigid | 4 | rollout |" in text
