"""The ONNX export and the NumPy runner against the JAX policy (the committed MLP policy and a
conv-encoder policy on random weights), and the export CLI's errors."""

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

import onnx  # noqa: E402

from mjxnav.deploy import export
from mjxnav.deploy import sim2sim
from mjxnav.learn.checkpoint import load_policy, save_policy  # noqa: E402
from mjxnav.config import ArenaConfig, TrainConfig, preset  # noqa: E402
from mjxnav.evaluation.trials import scenario_layouts  # noqa: E402
from mjxnav.learn.networks import Policy, make_networks  # noqa: E402
from mjxnav.task.observation import layout  # noqa: E402

POLICY = "policies/cpu"
TOLERANCE = 1e-5


@pytest.fixture(scope="module")
def policy():
    return load_policy(POLICY)


@pytest.fixture(scope="module")
def onnx_path(policy, tmp_path_factory):
    return export.export(policy, tmp_path_factory.mktemp("onnx") / "policy.onnx")


def jax_actions(policy, obs):
    return np.asarray(policy.networks.act(policy.params, jnp.asarray(obs), None, True))


def flown_observations(policy, trials=4, steps=100):
    """What the policy read flying fresh layouts of its arena in C MuJoCo (`sim2sim.fly`, no
    JAX in the loop)."""
    config = dataclasses.replace(policy.env_config, arena=ArenaConfig(), episode_steps=steps)
    layouts = scenario_layouts("random", trials, 3, config.arena)
    flights = sim2sim.fly(export.NumpyPolicy.from_policy(policy), layouts, config, record_obs=True)
    return flights.observations


def test_onnx_and_numpy_match_the_jax_policy(policy, onnx_path):
    session = export.onnx_session(onnx_path)
    numpy_policy = export.NumpyPolicy.from_npz(f"{POLICY}/policy.npz")
    rng = np.random.default_rng(0)
    random_obs = rng.uniform(-1.0, 1.0, (2000, 423)).astype(np.float32)
    flown_obs = flown_observations(policy)
    assert np.ptp(flown_obs[:, 4:421]) > 1.0  # the flights saw walls
    for obs in (random_obs, flown_obs):
        want = jax_actions(policy, obs)
        got = session.run(None, {"obs": obs})[0]
        assert got.shape == want.shape == (len(obs), 2) and got.dtype == np.float32
        assert np.max(np.abs(got - want)) <= TOLERANCE
        assert np.max(np.abs(numpy_policy(obs) - want)) <= TOLERANCE
        assert np.all(np.abs(got) <= 1.0)
    # Some actions saturate, so the clip is exercised.
    assert np.any(np.abs(jax_actions(policy, random_obs)) == 1.0)


def test_graph_has_a_symbolic_batch_no_randomness_and_metadata(policy, onnx_path):
    model = onnx.load(onnx_path)
    (inp,), (out,) = model.graph.input, model.graph.output
    assert inp.name == "obs" and out.name == "action"
    assert [d.dim_param or d.dim_value for d in inp.type.tensor_type.shape.dim] == ["batch", 423]
    assert [d.dim_param or d.dim_value for d in out.type.tensor_type.shape.dim] == ["batch", 2]
    ops = {n.op_type for n in model.graph.node}
    assert ops == {"MatMul", "Add", "LeakyRelu", "Clip"}
    meta = {p.key: p.value for p in model.metadata_props}
    assert float(meta["action_scale_mps"]) == policy.env_config.max_speed_cmd_mps == 3.0
    assert float(meta["control_period_s"]) == policy.env_config.control_period_s == 0.02
    assert meta["mjxnav_version"]
    assert meta["lidar_encoder"] == "mlp" and "conv" not in json.loads(meta["network"])
    assert json.loads(meta["collision_prevention"])["dist_m"] < 0  # trained without the limiter
    layout = json.loads(meta["observation_layout"])
    assert layout["lidar"]["slice"] == [4, 421] and layout["prev_action"]["slice"] == [421, 423]
    session = export.onnx_session(onnx_path)
    for batch in (1, 5):  # any batch size, the same rows the same actions
        obs = np.full((batch, 423), 0.3, np.float32)
        actions = session.run(None, {"obs": obs})[0]
        assert actions.shape == (batch, 2) and np.all(actions == actions[:1])


def test_the_frame_is_in_the_metadata_and_policy_json(policy, tmp_path):
    """The committed policy predates `obs_frame` and loads as "world"; a heading-frame policy
    says so in the ONNX metadata and its policy.json, and loads back as one."""
    assert "obs_frame" not in json.loads(Path(POLICY, "policy.json").read_text())["env_config"]
    assert policy.env_config.obs_frame == "world"
    meta = export.metadata(policy)
    assert meta["obs_frame"] == "world" and json.loads(meta["observation_layout"])["frame"] == "world"
    assert meta["action_meaning"] == "world-frame velocity command (vx, vy) = action * action_scale_mps"
    heading = dataclasses.replace(policy, env_config=dataclasses.replace(policy.env_config,
                                                                         obs_frame="heading"))
    meta = export.metadata(heading)
    assert meta["obs_frame"] == "heading" and json.loads(meta["observation_layout"])["frame"] == "heading"
    assert meta["action_meaning"].startswith("heading-frame velocity command")
    save_policy(tmp_path, heading.params, TrainConfig(env=heading.env_config, ppo=heading.ppo_config))
    doc = json.loads((tmp_path / "policy.json").read_text())
    assert doc["env_config"]["obs_frame"] == "heading" and doc["action"]["frame"] == "heading"
    assert doc["observation"]["fields"]["frame"] == "heading"
    assert load_policy(tmp_path).env_config.obs_frame == "heading"


def run_cli(*args):
    """The export command line in a fresh process. Without the tests' compile cache: XLA logs
    warnings to stderr when it loads a cached CPU program, beside the one line a bad input
    must print."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    return subprocess.run([sys.executable, "-m", "mjxnav.export", *args], capture_output=True,
                          text=True, timeout=300, env=env)


def test_cli_writes_the_graph(tmp_path):
    out = tmp_path / "deploy" / "policy.onnx"
    result = run_cli("--policy", POLICY, "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert out.is_file() and f"wrote {out}" in result.stdout
    onnx.checker.check_model(onnx.load(out))


@pytest.mark.slow
@pytest.mark.parametrize("case", ["missing", "old_format", "unwritable", "folder"])
def test_cli_bad_input_gets_one_line(tmp_path, case):
    policy, out = POLICY, tmp_path / "policy.onnx"
    if case == "missing":
        policy = str(tmp_path / "no_such_run")
    elif case == "old_format":
        run = tmp_path / "old"
        shutil.copytree(POLICY, run)
        doc = json.loads((run / "policy.json").read_text())
        doc["format"] = 0
        (run / "policy.json").write_text(json.dumps(doc))
        policy = str(run)
    elif case == "unwritable":
        blocker = tmp_path / "a_file"
        blocker.write_text("")
        out = blocker / "policy.onnx"  # a folder that is a file
    else:
        out = tmp_path
    result = run_cli("--policy", policy, "--out", str(out))
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    assert "Traceback" not in result.stderr and not (tmp_path / "policy.onnx").is_file()


# ------------------------------------------------------------------------- a conv-encoder actor


CONV = dict(lidar_encoder="conv", conv_channels=(6, 8, 5), conv_kernels=(7, 5, 3),
            conv_strides=(3, 2, 1))


def conv_policy(folder: Path, seed: int, privileged: bool = False, encoder: dict = CONV,
                env: dict | None = None) -> Policy:
    """A policy of the tiny preset with the LiDAR encoder `encoder` (PPOConfig fields; a conv
    stack by default) on random weights (random biases, output layer scaled so that most actions
    are not clipped), saved to `folder` and loaded back. `env`: EnvConfig fields to change."""
    cfg = preset("tiny")
    cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, privileged_critic=privileged,
                                                           **encoder),
                              env=dataclasses.replace(cfg.env, **(env or {})))
    obs_layout = layout(cfg.env)
    nets = make_networks(obs_layout.size, 2, cfg.ppo, obs_layout.size + 7 * privileged, obs_layout)
    params = nets.init(jax.random.PRNGKey(seed))
    rng = np.random.default_rng(seed)

    def perturb(path, x):
        name = jax.tree_util.keystr(path)
        if name.endswith("['bias']"):
            return x + 0.1 * jnp.asarray(rng.standard_normal(x.shape), x.dtype)
        return 30.0 * x if "Dense_2" in name else x

    params = params.replace(actor=jax.tree_util.tree_map_with_path(perturb, params.actor))
    save_policy(folder, params, cfg)
    return load_policy(folder)


def assert_runners_match_jax(policy: Policy, model, folder: Path, seed: int) -> None:
    """onnxruntime on `model`, NumPy from `folder`'s policy.npz and NumPy from the loaded policy
    all give the JAX policy's actions on 500 random observations, and on one without a batch
    axis, as a robot's loop calls it."""
    path = folder / "policy.onnx"
    path.write_bytes(model.SerializeToString())
    session = export.onnx_session(path)
    runners = {"onnxruntime": lambda obs: session.run(None, {"obs": obs})[0],
               "numpy_npz": export.NumpyPolicy.from_npz(folder / "policy.npz"),
               "numpy_policy": export.NumpyPolicy.from_policy(policy)}
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1.0, 1.0, (500, layout(policy.env_config).size)).astype(np.float32)
    want = jax_actions(policy, obs)
    assert np.mean(np.abs(want) < 1.0) > 0.2, "the actions are nearly all clipped"
    for name, run in runners.items():
        got = run(obs)
        assert got.shape == (500, 2) and got.dtype == np.float32, name
        np.testing.assert_allclose(got, want, atol=TOLERANCE, err_msg=name)
    np.testing.assert_allclose(runners["numpy_npz"](obs[0]), want[0], atol=TOLERANCE)


@pytest.mark.slow
@pytest.mark.parametrize("privileged", [False, True])
def test_conv_policy_onnx_and_numpy_match_jax(tmp_path, fresh_seed, privileged):
    policy = conv_policy(tmp_path, fresh_seed, privileged)
    assert "LidarConv_0" in policy.params.actor["params"]
    doc = json.loads((tmp_path / "policy.json").read_text())
    assert doc["network"]["lidar_encoder"] == "conv"
    assert doc["network"]["conv"]["lidar_slice"] == [4, 421]
    assert doc["network"]["conv"]["strides"] == [3, 2, 1]
    model = export.to_onnx(policy)  # checked with full_check inside
    onnx.checker.check_model(model, full_check=True)
    assert {"Conv", "Slice", "Concat", "Flatten"} <= {n.op_type for n in model.graph.node}
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta.keys() == export.metadata(policy).keys() and meta["lidar_encoder"] == "conv"
    assert json.loads(meta["network"])["conv"] == doc["network"]["conv"]
    assert_runners_match_jax(policy, model, tmp_path, fresh_seed)


def test_conv_policy_npz_without_its_json_is_refused(tmp_path, fresh_seed):
    conv_policy(tmp_path, fresh_seed)
    (tmp_path / "policy.json").unlink()
    with pytest.raises(export.ExportError, match="holds a conv LiDAR encoder") as e:
        export.NumpyPolicy.from_npz(tmp_path / "policy.npz")
    assert len(str(e.value).splitlines()) == 1


def test_conv_policy_cli_export(tmp_path, fresh_seed):
    conv_policy(tmp_path, fresh_seed)
    result = run_cli("--policy", str(tmp_path))
    assert result.returncode == 0, result.stderr
    onnx.checker.check_model(onnx.load(tmp_path / "policy.onnx"), full_check=True)


# ------------------------------------------------------------------------- a min-pool actor

POOL = dict(lidar_encoder="minpool", pool_beams=9)


@pytest.mark.parametrize("privileged", [False, True])
def test_pool_policy_onnx_and_numpy_match_jax(tmp_path, fresh_seed, privileged):
    """The min-pool actor (417 beams in 46 sectors of 9 and one of 3, padded in the graph) run
    by onnxruntime and by NumPy from its files, against JAX, on observations whose ranges hold
    distinct values so that each sector's minimum is a different beam."""
    policy = conv_policy(tmp_path, fresh_seed, privileged, POOL)
    assert set(policy.params.actor["params"]) == {"MLP_0"}
    doc = json.loads((tmp_path / "policy.json").read_text())
    assert doc["network"]["lidar_encoder"] == "minpool"
    assert {k: doc["network"]["minpool"][k] for k in ("lidar_slice", "pool_beams", "sectors")} == {
        "lidar_slice": [4, 421], "pool_beams": 9, "sectors": 47}
    model = export.to_onnx(policy)
    assert {"Slice", "Pad", "Reshape", "ReduceMin", "Concat"} <= {n.op_type for n in model.graph.node}
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["lidar_encoder"] == "minpool"
    assert json.loads(meta["network"])["minpool"] == doc["network"]["minpool"]
    assert_runners_match_jax(policy, model, tmp_path, fresh_seed)


def test_pool_policy_with_a_scan_memory_onnx_and_numpy_match_jax(tmp_path, fresh_seed):
    """A min-pool actor whose observation also holds a scan memory (2 frames of 47 sectors
    between the scan and the previous action): the graph pools the scan only and passes the
    memory through, as the JAX actor does; metadata and policy.json describe the memory."""
    memory = dict(scan_memory_frames=2, scan_memory_period_steps=5)
    policy = conv_policy(tmp_path, fresh_seed, False, POOL, memory)
    assert layout(policy.env_config).size == 423 + 94
    doc = json.loads((tmp_path / "policy.json").read_text())
    assert doc["network"]["minpool"]["lidar_slice"] == [4, 421]
    model = export.to_onnx(policy)
    meta = {p.key: p.value for p in model.metadata_props}
    described = json.loads(meta["observation_layout"])["scan_memory"]
    assert described["slice"] == [421, 515] and described["frames"] == 2
    assert described["period_steps"] == 5 and described["sector_beams"] == 9
    assert_runners_match_jax(policy, model, tmp_path, fresh_seed)


def test_pool_policy_npz_without_its_json_fails_clearly(tmp_path, fresh_seed):
    """Without policy.json a min-pool actor's arrays look like an MLP's over 53 values: running
    it on a 423-value observation says so in one line instead of a shape error of NumPy's."""
    conv_policy(tmp_path, fresh_seed, encoder=POOL)
    (tmp_path / "policy.json").unlink()
    run = export.NumpyPolicy.from_npz(tmp_path / "policy.npz")
    with pytest.raises(export.ExportError, match="reads 53 values but the observation has 423") as e:
        run(np.zeros((2, 423), np.float32))
    assert len(str(e.value).splitlines()) == 1


# ------------------------------------------------------------------------- both: a convpool actor

CONVPOOL = dict(CONV, lidar_encoder="convpool", pool_beams=7)


@pytest.mark.parametrize("privileged", [False, True])
def test_convpool_policy_onnx_and_numpy_match_jax(tmp_path, fresh_seed, privileged):
    """The convpool actor (60 sectors of 7 beams, the last of 4, then the conv features of the
    same ranges) run by onnxruntime and by NumPy from its files, against JAX; policy.json and
    the graph's metadata describe both branches."""
    policy = conv_policy(tmp_path, fresh_seed, privileged, CONVPOOL)
    assert set(policy.params.actor["params"]) == {"LidarConv_0", "MLP_0"}
    doc = json.loads((tmp_path / "policy.json").read_text())["network"]
    assert doc["lidar_encoder"] == "convpool"
    assert doc["mlp_input"].index("minpool's m") < doc["mlp_input"].index("conv's y")
    assert "mlp_input" not in doc["conv"] and "mlp_input" not in doc["minpool"]
    assert doc["conv"]["lidar_slice"] == doc["minpool"]["lidar_slice"] == [4, 421]
    assert doc["conv"]["strides"] == [3, 2, 1]
    assert (doc["minpool"]["pool_beams"], doc["minpool"]["sectors"]) == (7, 60)
    model = export.to_onnx(policy)
    ops = {n.op_type for n in model.graph.node}
    assert {"Conv", "Pad", "ReduceMin", "Flatten", "Concat"} <= ops
    concat = [n for n in model.graph.node if n.output == ["mlp_input"]][0]
    assert list(concat.input) == ["obs_before_lidar", "pool_features", "conv_features",
                                  "obs_after_lidar"]
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["lidar_encoder"] == "convpool" and json.loads(meta["network"]) == doc
    assert_runners_match_jax(policy, model, tmp_path, fresh_seed)


def _broken(folder: Path, edit) -> dict:
    doc = json.loads((folder / "policy.json").read_text())
    edit(doc["network"])
    (folder / "policy.json").write_text(json.dumps(doc))
    return doc


@pytest.mark.parametrize("edit, needle", [
    (lambda n: n.pop("minpool"), "KeyError: 'minpool'"),
    (lambda n: n["minpool"].update(lidar_slice=[4, 400]), r"must read the conv's slice \[4, 421\]"),
    (lambda n: n["minpool"].update(pool_beams=0), "in sectors of >= 1 beam"),
])
def test_convpool_policy_npz_with_a_broken_json_fails_clearly(tmp_path, fresh_seed, edit, needle):
    """A convpool policy.json without its network.minpool entry, or one whose minima would read
    other ranges than the convolution or sectors of no beam: NumPy says what it read, in one
    line, instead of running another network."""
    conv_policy(tmp_path, fresh_seed, encoder=CONVPOOL)
    _broken(tmp_path, edit)
    with pytest.raises(export.ExportError, match=needle) as e:
        export.NumpyPolicy.from_npz(tmp_path / "policy.npz")
    assert len(str(e.value).splitlines()) == 1 and "network.conv" in str(e.value)


@pytest.mark.parametrize("encoder", ["conv", "convpool"])
def test_conv_json_beside_arrays_without_conv_layers_is_refused(tmp_path, fresh_seed, encoder):
    """A min-pool policy.npz beside a policy.json that says conv or convpool (files of two
    policies mixed up): refused at load, in one line, not run as an MLP."""
    conv_policy(tmp_path, fresh_seed, encoder=POOL)
    _broken(tmp_path, lambda n: n.update(lidar_encoder=encoder))
    with pytest.raises(export.ExportError, match=f'says lidar_encoder="{encoder}" but .* holds no '
                                                 "conv layers") as e:
        export.NumpyPolicy.from_npz(tmp_path / "policy.npz")
    assert len(str(e.value).splitlines()) == 1
