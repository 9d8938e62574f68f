"""Sim-to-sim: C MuJoCo's LiDAR, collision geometry and flights against the JAX ones."""

import dataclasses
import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

pytest.importorskip("onnxruntime")

from mjxnav.sim import arena
from mjxnav.sim import lidar
from mjxnav.task import observation
from mjxnav.deploy import sim2sim
from mjxnav.learn.checkpoint import load_policy  # noqa: E402
from mjxnav.config import ArenaConfig, CollisionPreventionConfig, LidarConfig  # noqa: E402
from mjxnav.task.env import NavEnv  # noqa: E402
from mjxnav.evaluation.trials import run_trials, scenario_layouts  # noqa: E402
from mjxnav.deploy.export import NumpyPolicy  # noqa: E402

POLICY = "policies/cpu"


def scene(layout):
    model = mujoco.MjModel.from_xml_string(arena.to_mjcf(layout))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


def test_multiray_lidar_and_scene_clearance_match_the_analytic_ones():
    """mj_multiRay on the exported scene against mjxnav.sim.lidar, and the clearance read from the
    scene's geoms against arena.distance_to_obstacles, at free points of fresh random layouts."""
    rng = np.random.default_rng(3)
    compared = 0
    for k in range(4):
        layout = arena.scenario("random", jax.random.PRNGKey(100 + k))
        model, data = scene(layout)
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, arena.VEHICLE_BODY)
        sensor = sim2sim.Lidar(LidarConfig(), body)
        obstacles = sim2sim.SceneObstacles.of(model, data)
        lo, hi = np.asarray(layout.bounds)
        for _ in range(8):
            xy = rng.uniform(lo + 0.3, hi - 0.3)
            clearance = float(arena.distance_to_obstacles(layout, jnp.asarray(xy)))
            assert abs(obstacles.clearance(np.array([*xy, 1.0])) - clearance) < 1e-5
            if clearance < 0.25:  # where the vehicle's footprint cannot be
                continue
            yaw = rng.uniform(-np.pi, np.pi)
            want = np.asarray(lidar.scan(layout, jnp.asarray(xy, jnp.float32), yaw))
            got = sensor.scan(model, data, np.array([*xy, 1.0]), yaw)
            assert np.max(np.abs(got - want)) < 1e-4
            assert np.min(got) < 5.0  # an enclosure is always in range somewhere
            compared += 1
    assert compared >= 20


def test_c_mujoco_flights_match_the_jax_ones():
    """Short flights of the committed policy in C MuJoCo (NumPy runner) and in the rigid
    backend: the same outcomes, and the vehicle ends within a centimetre."""
    policy = load_policy(POLICY)
    config = dataclasses.replace(policy.env_config, arena=ArenaConfig(), episode_steps=60)
    layouts = jax.tree_util.tree_map(
        lambda a, b: jnp.concatenate([a, b]),
        scenario_layouts("6x6", 2, 0, config.arena),
        scenario_layouts("random", 2, 0, config.arena))
    flights = sim2sim.fly(NumpyPolicy.from_policy(policy), layouts, config, record_obs=True)
    rollout = run_trials(policy, NavEnv(config), layouts)
    length = np.asarray(rollout.outcome["length"]).astype(int)
    np.testing.assert_array_equal(flights.length, length)
    for name in ("success", "collision", "timeout"):
        np.testing.assert_array_equal(getattr(flights, name), np.asarray(rollout.outcome[name]) > 0)
    end = np.asarray(rollout.position)[length - 1, np.arange(4)]
    assert np.max(np.linalg.norm(flights.final_position - end, axis=-1)) < 0.01
    moved = np.linalg.norm(flights.final_position[:, :2] - np.asarray(layouts.start), axis=-1)
    assert np.all(moved > 0.2)
    assert flights.observations.shape == (int(flights.length.sum()), 423)


def env_flights(policy, env, layouts, steps):
    """NavEnv flights of the policy mean: the observations it read (steps, N, obs_size), the
    positions at the end of each step (steps, N, 3) and the done flags (steps, N)."""
    n = layouts.start.shape[0]

    def run(layouts):
        state = jax.vmap(env.reset_to)(layouts, jax.random.split(jax.random.PRNGKey(0), n))

        def body(state, _):
            action = policy.networks.act(policy.params, state.obs, None, True)
            after = jax.vmap(env.step)(state, action)
            return after, (state.obs, after.info["nav"].final_position, after.done)

        return jax.lax.scan(body, state, None, length=steps)[1]

    return [np.asarray(x) for x in jax.jit(run)(layouts)]


@pytest.mark.slow
def test_heading_frame_numpy_path_builds_the_env_observation(fresh_seed):
    """obs_frame="heading" at fresh random start headings: C MuJoCo's NumPy path (`sim2sim.fly`)
    builds the env's observation (the same at the start, close along the flights: the goal
    offset and velocity turned by the yaw, the scan at it), and flies the same flights (the
    action turned into the world frame alike): same lengths, ends within a centimetre."""
    rng = np.random.default_rng(fresh_seed)
    policy = load_policy(POLICY)
    config = dataclasses.replace(policy.env_config, arena=ArenaConfig(), episode_steps=60,
                                 obs_frame="heading")
    n = 3
    layouts = scenario_layouts("6x6", n, int(rng.integers(1000)), config.arena)
    layouts = layouts.replace(start_yaw=jnp.asarray(rng.uniform(-0.6, 0.6, n), jnp.float32))
    flights = sim2sim.fly(NumpyPolicy.from_policy(policy), layouts, config, record_obs=True)
    obs, position, done = env_flights(policy, NavEnv(config), layouts, config.episode_steps)
    length = np.where(done.any(axis=0), done.argmax(axis=0) + 1, config.episode_steps)
    np.testing.assert_array_equal(flights.length, length)
    end = position[length - 1, np.arange(n)]
    # 1 cm, as in the world-frame test above: a beam that passes within the backends' rounding of
    # a corner may read the wall in one and miss it in the other, and an unsaturated action then
    # moves the flight by a few millimetres.
    assert np.max(np.linalg.norm(flights.final_position - end, axis=-1)) < 1e-2
    # While every trial flies, each step records one observation per trial, in trial order.
    k = int(length.min())
    flown = flights.observations[:k * n].reshape(k, n, -1)
    assert np.max(np.abs(flown[0] - obs[0])) < 1e-4  # the same state: the same observation
    np.testing.assert_allclose(flown[:, :, :4], obs[:k, :, :4], atol=1e-4)  # goal, velocity
    assert np.median(np.abs(flown[:, :, 4:421] - obs[:k, :, 4:421])) < 1e-4  # the scan
    np.testing.assert_allclose(flown[:, :, 421:], obs[:k, :, 421:], atol=1e-4)  # prev. action
    # In the heading frame indeed: the first goal offsets are the world ones turned by -yaw.
    world_goal = np.asarray(layouts.goal - layouts.start) / config.goal_scale_m
    yaw = np.asarray(layouts.start_yaw, np.float64)
    turned = np.stack([np.cos(yaw) * world_goal[:, 0] + np.sin(yaw) * world_goal[:, 1],
                       -np.sin(yaw) * world_goal[:, 0] + np.cos(yaw) * world_goal[:, 1]], -1)
    np.testing.assert_allclose(flown[0, :, :2], np.clip(turned, -1, 1), atol=1e-5)


def test_scan_memory_numpy_path_builds_the_env_observation(fresh_seed):
    """With a scan memory (3 frames, 4 steps apart), C MuJoCo's NumPy path keeps the history as
    NavEnv does: flown by a fixed random linear controller of the whole observation (memory
    included), the recorded memories match the env's (close along the flights, as the scan), and
    the flights are the same (lengths, ends within a centimetre)."""
    rng = np.random.default_rng(fresh_seed)
    policy = load_policy(POLICY)
    config = dataclasses.replace(policy.env_config, arena=ArenaConfig(), episode_steps=40,
                                 scan_memory_frames=3, scan_memory_period_steps=4)
    env = NavEnv(config)
    memory = env.obs_layout.slice("scan_memory")
    weights = rng.normal(0.0, 0.05, (observation.layout(config).size, 2))
    weights[memory] *= 4.0  # the memory matters to the flight
    bias = rng.uniform(-0.6, 0.6, 2)
    n = 3
    layouts = scenario_layouts("6x6", n, int(rng.integers(1000)), config.arena)
    flights = sim2sim.fly(lambda obs: np.tanh(obs @ weights + bias).astype(np.float32), layouts,
                          config, record_obs=True)

    def run(layouts):
        state = jax.vmap(env.reset_to)(layouts, jax.random.split(jax.random.PRNGKey(0), n))

        def body(state, _):
            action = jnp.tanh(state.obs @ jnp.asarray(weights, jnp.float32) + jnp.asarray(bias, jnp.float32))
            after = jax.vmap(env.step)(state, action)
            return after, (state.obs, after.info["nav"].final_position, after.done)

        return jax.lax.scan(body, state, None, length=config.episode_steps)[1]

    obs, position, done = [np.asarray(x) for x in jax.jit(run)(layouts)]
    length = np.where(done.any(axis=0), done.argmax(axis=0) + 1, config.episode_steps)
    np.testing.assert_array_equal(flights.length, length)
    end = position[length - 1, np.arange(n)]
    assert np.max(np.linalg.norm(flights.final_position - end, axis=-1)) < 1e-2
    k = int(length.min())
    assert k > 12, "the flights should outlast the memory's 12 steps"
    flown = flights.observations[:k * n].reshape(k, n, -1)
    assert np.max(np.abs(flown[0] - obs[0])) < 1e-4
    assert np.median(np.abs(flown[:, :, memory] - obs[:k, :, memory])) < 1e-4
    # The memory is not the present scan (pooled alike; the encoding keeps the order of ranges,
    # so the minimum of encoded ranges is the encoded minimum): the vehicle moved in between.
    present = observation.sector_minima(obs[k - 1, :, 4:421], 9)
    assert np.max(np.abs(obs[k - 1, :, memory][:, :47] - present)) > 0.01


@pytest.mark.slow
def test_cli_writes_the_comparison(tmp_path):
    out = tmp_path / "s2s"
    result = subprocess.run(
        [sys.executable, "-m", "mjxnav.sim2sim", "--policy", POLICY, "--out", str(out),
         "--scenarios", "env2", "--trials", "2", "--mjx-backend", "rigid",
         "--latency-repeats", "50"], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    doc = json.loads((out / "results.json").read_text())
    s = doc["scenarios"]["env2"]
    assert s["trials"] == 2 and s["start_jitter_m"] == 0.2 and isinstance(s["agree"], bool)
    assert {"success_rate", "success_ci95", "collision_rate"} <= set(s["mujoco"])
    assert 0 <= s["end_position_gap_m"]["median"] <= s["end_position_gap_m"]["max"] < 0.05
    for runtime in ("onnxruntime", "numpy"):
        assert 0 < doc["latency_per_action"][runtime]["median_s"] < 1e-3
    assert (out / "policy.onnx").is_file() and "| env2 |" in (out / "results.md").read_text()


@pytest.mark.slow
def test_cli_bad_input_gets_one_line(tmp_path):
    result = subprocess.run([sys.executable, "-m", "mjxnav.sim2sim", "--policy",
                             str(tmp_path / "none")], capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert result.stderr.strip().startswith("error: ") and len(result.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_cli_flies_a_conv_policy_from_a_checkpoint(tmp_path):
    """A conv-encoder run that has only checkpoints: sim2sim exports and flies its conv actor
    and times the NumPy runner on policy files it writes (a checkpoint holds no actor/ arrays)."""
    from mjxnav.learn import checkpoint
    from mjxnav.cli import train

    run = tmp_path / "conv"
    assert train.main(["--preset", "tiny", "--run-dir", str(run), "--ppo.lidar-encoder", "conv",
                       "--ppo.conv-channels", "4", "--ppo.conv-kernels", "9",
                       "--ppo.conv-strides", "5"]) == 0
    (run / "policy.json").unlink()
    (run / "policy.npz").unlink()
    assert checkpoint.load_policy(run).networks.actor.encoder is not None
    out = tmp_path / "s2s"
    result = subprocess.run(
        [sys.executable, "-m", "mjxnav.sim2sim", "--policy", str(run), "--out", str(out),
         "--scenarios", "env2", "--trials", "1", "--mjx-backend", "rigid", "--runtime", "numpy",
         "--latency-repeats", "20"], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    doc = json.loads((out / "results.json").read_text())
    assert doc["scenarios"]["env2"]["trials"] == 1
    for runtime in ("onnxruntime", "numpy"):
        assert 0 < doc["latency_per_action"][runtime]["median_s"] < 1e-2
    assert json.loads((out / "policy.json").read_text())["network"]["lidar_encoder"] == "conv"


@pytest.mark.slow  # end-to-end size: the slow tier (the fast one stays under 5 minutes)
def test_collision_prevention_numpy_path_flies_the_env_flights(fresh_seed):
    """With the LiDAR velocity limiter on (`mjxnav.sim.safety`), C MuJoCo's NumPy path limits the
    command as NavEnv does: flown by a fixed random linear controller biased into the walls,
    the same flights (lengths, ends within a centimetre), and the limiter did act (without it
    the same controller collides where with it it does not, or flies elsewhere)."""
    rng = np.random.default_rng(fresh_seed)
    policy = load_policy(POLICY)
    on = dataclasses.replace(policy.env_config, arena=ArenaConfig(), episode_steps=80,
                             collision_prevention=CollisionPreventionConfig(dist_m=0.35))
    weights = rng.normal(0.0, 0.05, (observation.layout(on).size, 2))
    bias = rng.uniform(-1.0, 1.0, 2)
    bias *= 1.5 / np.abs(bias).max()  # saturating: full speed toward a wall or corner
    n = 3
    layouts = scenario_layouts("6x6", n, int(rng.integers(1000)), on.arena)

    def act(obs):
        return np.tanh(obs @ weights + bias).astype(np.float32)

    def env_run(config):
        env = NavEnv(config)

        def run(layouts):
            state = jax.vmap(env.reset_to)(layouts, jax.random.split(jax.random.PRNGKey(0), n))

            def body(state, _):
                action = jnp.tanh(state.obs @ jnp.asarray(weights, jnp.float32)
                                  + jnp.asarray(bias, jnp.float32))
                after = jax.vmap(env.step)(state, action)
                return after, (after.info["nav"].final_position, after.done)

            return jax.lax.scan(body, state, None, length=config.episode_steps)[1]

        position, done = [np.asarray(x) for x in jax.jit(run)(layouts)]
        length = np.where(done.any(axis=0), done.argmax(axis=0) + 1, config.episode_steps)
        return length, position[length - 1, np.arange(n)]

    flights = sim2sim.fly(act, layouts, on)
    length, end = env_run(on)
    np.testing.assert_array_equal(flights.length, length)
    assert np.max(np.linalg.norm(flights.final_position - end, axis=-1)) < 1e-2
    off_length, off_end = env_run(dataclasses.replace(on, collision_prevention=CollisionPreventionConfig()))
    assert np.any(off_length != length) or np.max(np.linalg.norm(off_end - end, axis=-1)) > 0.05
