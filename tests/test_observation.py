"""mjxnav.task.observation: the one layout the env builds and every consumer decodes."""

import dataclasses
import json
import typing

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxnav.sim import arena
from mjxnav.sim import lidar
from mjxnav.task import observation
from mjxnav.config import ConfigError, EnvConfig, LidarConfig, ObsFrame
from mjxnav.task.env import NavEnv


def _fresh_values(layout, rng, batch):
    """Physical values inside each field's unclipped range, drawn fresh (no fixed seed)."""
    goal = layout.field("goal").scale
    speed = layout.field("velocity").scale
    r = layout.field("lidar").range_m
    return {"goal": rng.uniform(-goal, goal, (batch, 2)),
            "velocity": rng.uniform(-speed, speed, (batch, 2)),
            "lidar": rng.uniform(0.0, r, (batch, layout.field("lidar").size)),
            "prev_action": rng.uniform(-1.0, 1.0, (batch, 2))}


def test_default_layout_is_the_papers_423_values():
    lay = observation.layout(EnvConfig())
    assert lay.names == ("goal", "velocity", "lidar", "prev_action")
    assert lay.size == 423 == observation.layout(EnvConfig()).size
    assert [lay.slice(n) for n in lay.names] == [slice(0, 2), slice(2, 4), slice(4, 421),
                                                 slice(421, 423)]
    assert lay.sensed_size == 421
    doc = json.loads(json.dumps(lay.describe()))
    assert doc["order"] == list(lay.names) and doc["size"] == 423
    assert doc["lidar"]["slice"] == [4, 421] and doc["lidar"]["num_beams"] == 417
    assert doc["goal"]["goal_scale_m"] == 15.0 and doc["velocity"]["velocity_scale_mps"] == 5.0
    assert doc["prev_action"]["sensed"] is False


@pytest.mark.parametrize("xp", [np, jnp], ids=["numpy", "jax"])
def test_encode_decode_split_build_round_trip_on_fresh_inputs(xp, fresh_seed):
    seed = fresh_seed
    rng = np.random.default_rng(seed)
    cfg = EnvConfig(goal_scale_m=float(rng.uniform(5, 20)), velocity_scale_mps=float(rng.uniform(1, 6)),
                    lidar=LidarConfig(num_beams=int(rng.integers(3, 500)), range_m=float(rng.uniform(2, 10))))
    lay = observation.layout(cfg)
    assert lay.size == observation.layout(cfg).size == 6 + cfg.lidar.num_beams
    values = {k: xp.asarray(v, xp.float32) for k, v in _fresh_values(lay, rng, 64).items()}
    obs = lay.encode(values)
    assert obs.shape == (64, lay.size) and float(obs.min()) >= -1 and float(obs.max()) <= 1
    for name in lay.names:
        np.testing.assert_allclose(np.asarray(lay.decode(obs, name)), np.asarray(values[name]),
                                   rtol=1e-5, atol=1e-5, err_msg=f"{name}, seed {seed}")
    parts = lay.split(obs)
    assert list(parts) == list(lay.names)
    np.testing.assert_array_equal(np.asarray(lay.build(parts)), np.asarray(obs))
    # One observation (no batch axis) decodes the same as its row of the batch.
    np.testing.assert_array_equal(np.asarray(lay.decode(obs[3], "lidar")),
                                  np.asarray(lay.decode(obs, "lidar"))[3])


def test_encode_clips_and_zeroes_nan_as_the_env_does():
    lay = observation.layout(EnvConfig())
    values = {"goal": np.array([100.0, -100.0]), "velocity": np.array([np.nan, 1.0]),
              "lidar": np.full(417, 5.0), "prev_action": np.array([0.5, -0.25])}
    obs = lay.encode(values)
    np.testing.assert_array_equal(obs[:2], [1.0, -1.0])
    assert obs[2] == 0.0 and obs[3] == np.float64(1.0) / 5.0
    np.testing.assert_array_equal(obs[4:421], 1.0)
    np.testing.assert_array_equal(obs[421:], [0.5, -0.25])


def test_layout_errors_name_the_field():
    lay = observation.layout(EnvConfig())
    with pytest.raises(KeyError, match="no field 'sonar'"):
        lay.slice("sonar")
    parts = lay.split(np.zeros(423))
    with pytest.raises(ValueError, match="'lidar' has 417 values"):
        lay.build({**parts, "lidar": np.zeros(10)})
    with pytest.raises(KeyError, match="exactly goal, velocity, lidar, prev_action"):
        lay.build({k: v for k, v in parts.items() if k != "goal"})
    with pytest.raises(ValueError, match="sensed observation fields must come first"):
        observation.ObservationLayout((observation.Field("a", 1, "", sensed=False),
                                       observation.Field("b", 1, "")))
    with pytest.raises(ValueError, match="distinct names"):
        observation.ObservationLayout((observation.Field("a", 1, ""), observation.Field("a", 2, "")))


def test_the_env_builds_its_observation_with_the_layout_of_its_config():
    """A non-default sensor (31 beams over 180 degrees, 3 m) and scales: the env's first
    observation decodes, field by field, to the goal offset, velocity, scan and action."""
    cfg = EnvConfig(scenario="6x6", backend="rigid", goal_scale_m=9.0, velocity_scale_mps=2.0,
                    lidar=LidarConfig(num_beams=31, fov_deg=180.0, range_m=3.0))
    env = NavEnv(cfg)
    assert env.obs_layout is observation.layout(cfg) and env.observation_size == 37
    lay = arena.scenario("9x9", jax.random.PRNGKey(7), cfg.arena)
    state = jax.jit(env.reset_to)(lay, jax.random.PRNGKey(0))
    obs = np.asarray(state.obs)
    assert obs.shape == (37,)
    decoded = env.obs_layout.split(obs)
    np.testing.assert_allclose(env.obs_layout.decode(obs, "goal"),
                               np.clip((lay.goal - lay.start) / 9.0, -1, 1) * 9.0, atol=1e-5)
    np.testing.assert_allclose(decoded["velocity"], 0.0, atol=1e-5)
    np.testing.assert_allclose(env.obs_layout.decode(obs, "lidar"),
                               lidar.scan(lay, lay.start, lay.start_yaw, cfg.lidar), atol=1e-5)
    np.testing.assert_array_equal(decoded["prev_action"], 0.0)
    assert observation.layout(dataclasses.replace(cfg, lidar=LidarConfig())).size == 423


def _turn(angle, vectors):
    """R(angle) @ v for each row, written out (the hand computation)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c * vectors[:, 0] - s * vectors[:, 1], s * vectors[:, 0] + c * vectors[:, 1]], -1)


@pytest.mark.parametrize("xp", [np, jnp], ids=["numpy", "jax"])
def test_heading_frame_turns_goal_and_velocity_and_the_action(xp, fresh_seed):
    """At fresh random headings: "heading" encodes R(-yaw) of the world goal offset and velocity
    and leaves the scan and the previous action alone; `command_to_world` is R(yaw) action.
    "world" ignores the heading: the observation of before, the action itself."""
    rng = np.random.default_rng(fresh_seed)
    world = observation.layout(EnvConfig())
    heading = observation.layout(EnvConfig(obs_frame="heading"))
    assert (world.frame, heading.frame) == ("world", "heading")
    n = 64
    values = _fresh_values(world, rng, n)
    for name in ("goal", "velocity"):  # inside the scale whichever way they turn
        values[name] = values[name] / np.sqrt(2)
    yaw = rng.uniform(-np.pi, np.pi, n)
    cast = lambda v: xp.asarray(v, xp.float32)  # noqa: E731
    values32 = {k: cast(v) for k, v in values.items()}
    obs = np.asarray(heading.encode(values32, heading_rad=cast(yaw)))
    np.testing.assert_allclose(obs[:, 0:2], _turn(-yaw, values["goal"]) / 15.0, atol=1e-6)
    np.testing.assert_allclose(obs[:, 2:4], _turn(-yaw, values["velocity"]) / 5.0, atol=1e-6)
    plain = np.asarray(world.encode(values32))
    np.testing.assert_array_equal(obs[:, 4:], plain[:, 4:])
    np.testing.assert_array_equal(np.asarray(world.encode(values32, heading_rad=cast(yaw))), plain)

    action = rng.uniform(-1, 1, (n, 2))
    np.testing.assert_allclose(np.asarray(heading.command_to_world(cast(action), cast(yaw))),
                               _turn(yaw, action), atol=1e-6)
    assert world.command_to_world(action, yaw) is action
    # Out and back: the observed velocity of a vehicle flying its command is the action.
    back = heading.decode(heading.encode({**values32, "velocity": heading.command_to_world(
        cast(action), cast(yaw)) * 2.0}, heading_rad=cast(yaw)), "velocity")
    np.testing.assert_allclose(np.asarray(back), action * 2.0, atol=1e-5)


def test_the_frame_is_named_and_checked():
    assert observation.FRAMES == typing.get_args(ObsFrame)
    heading = observation.layout(EnvConfig(obs_frame="heading"))
    doc = heading.describe()
    assert doc["frame"] == "heading" and observation.layout(EnvConfig()).describe()["frame"] == "world"
    assert doc["goal"]["planar"] and doc["velocity"]["planar"] and not doc["lidar"]["planar"]
    assert "heading frame" in doc["goal"]["meaning"] and "heading" in heading.action_meaning()
    values = _fresh_values(heading, np.random.default_rng(0), 1)
    with pytest.raises(ValueError, match="needs the heading"):
        heading.encode(values)
    with pytest.raises(ValueError, match="frame must be one of world, heading"):
        observation.ObservationLayout(heading.fields, frame="body")
    with pytest.raises(ConfigError, match=r"env\.obs_frame"):
        EnvConfig(obs_frame="body")


# ------------------------------------------------------------------------------ scan memory


def _plain_sector_minima(ranges, beams):
    """The minimum of each run of `beams` beams, the last run the remainder: a plain loop."""
    return np.array([min(ranges[j:j + beams]) for j in range(0, len(ranges), beams)])


@pytest.mark.parametrize("xp", [np, jnp], ids=["numpy", "jax"])
def test_scan_memory_reads_earlier_scans_pooled(xp, fresh_seed):
    """At a fresh random size, period, frame count and sector width, over a sequence of fresh
    random scans: after `start` on the first and read-then-push on each, the memory at step t
    holds, newest first, the sector minima of the scans of steps t - period, t - 2 period, ...
    (the first scan where that is before the start), each computed by a plain loop."""
    rng = np.random.default_rng(fresh_seed)
    beams_total = int(rng.integers(5, 120))
    frames, period = int(rng.integers(1, 5)), int(rng.integers(1, 7))
    beams = int(rng.integers(1, beams_total + 1))
    cfg = EnvConfig(lidar=LidarConfig(num_beams=beams_total), scan_memory_frames=frames,
                    scan_memory_period_steps=period, scan_memory_beams=beams)
    memory = observation.layout(cfg).field("scan_memory")
    assert isinstance(memory, observation.ScanMemory)
    sectors = -(-beams_total // beams)
    assert (memory.sectors, memory.size, memory.length) == (sectors, frames * sectors, frames * period)
    scans = rng.uniform(0.0, 5.0, (3 * frames * period + 2, beams_total)).astype(np.float32)
    history = memory.start(xp.asarray(scans[0]), xp)
    for t, scan in enumerate(scans):
        got = np.asarray(memory.read(history)).reshape(frames, sectors)
        want = [_plain_sector_minima(scans[max(t - k * period, 0)], beams) for k in range(1, frames + 1)]
        np.testing.assert_array_equal(got, np.stack(want), err_msg=f"step {t}")
        history = memory.push(history, xp.asarray(scan), xp)
    # A batch of scans pools row by row, as one scan does.
    batch = xp.asarray(scans[:4])
    np.testing.assert_array_equal(np.asarray(observation.sector_minima(batch, beams)),
                                  np.stack([_plain_sector_minima(s, beams) for s in scans[:4]]))


def test_scan_memory_is_a_sensed_field_after_the_scan_and_off_by_default():
    assert "scan_memory" not in observation.layout(EnvConfig()).names
    cfg = EnvConfig(scan_memory_frames=3, scan_memory_period_steps=4)
    lay = observation.layout(cfg)
    assert lay.names == ("goal", "velocity", "lidar", "scan_memory", "prev_action")
    assert lay.slice("scan_memory") == slice(421, 421 + 3 * 47)
    assert lay.size == observation.layout(cfg).size == 423 + 141 and lay.sensed_size == 421 + 141
    doc = json.loads(json.dumps(lay.describe()))["scan_memory"]
    assert {k: doc[k] for k in ("frames", "period_steps", "sector_beams", "sectors", "range_m")} == {
        "frames": 3, "period_steps": 4, "sector_beams": 9, "sectors": 47, "range_m": 5.0}
    assert doc["sensed"] and "newest first" in doc["meaning"]


@pytest.mark.parametrize("field,value,allowed", [
    ("scan_memory_frames", -1, r"\[0, 16\]"), ("scan_memory_frames", 2.5, r"\[0, 16\]"),
    ("scan_memory_period_steps", 0, r"\[1, 50\]"), ("scan_memory_beams", 418, r"\[1, 417\]")])
def test_scan_memory_config_errors_name_the_field(field, value, allowed):
    with pytest.raises(ConfigError, match=rf"env\.{field} must be a whole number in {allowed}"):
        EnvConfig(**{"scan_memory_frames": 1, field: value})


@pytest.mark.slow
def test_the_env_remembers_the_scans_of_its_episode(fresh_seed):
    """NavEnv with a memory (2 frames, 3 steps apart) flown under fresh random actions through
    several short episodes: every observation's memory is the pooled scan part of the
    observations 3 and 6 steps before it within the same episode (its first where that is
    before the episode's start), read back from the observations themselves; and the ended
    episodes' final observations remember their own episode."""
    rng = np.random.default_rng(fresh_seed)
    cfg = EnvConfig(scenario="6x6", backend="rigid", episode_steps=9, scan_memory_frames=2,
                    scan_memory_period_steps=3, scan_memory_beams=int(rng.integers(4, 12)))
    env = NavEnv(cfg)
    lay = env.obs_layout
    state = jax.jit(env.reset)(jax.random.PRNGKey(int(rng.integers(1 << 30))))
    step = jax.jit(env.step)
    obs, starts, finals = [np.asarray(state.obs)], [0], {}
    for t in range(1, 25):
        state = step(state, jnp.asarray(rng.uniform(-1, 1, 2), jnp.float32))
        obs.append(np.asarray(state.obs))
        if bool(state.done):
            starts.append(t)
            finals[t] = np.asarray(state.info["final_obs"])
    assert len(starts) >= 3, "the flights should span several episodes"
    scans = [lay.decode(o, "lidar") for o in obs]
    beams = cfg.scan_memory_beams
    for t, o in enumerate(obs):
        first = max(s for s in starts if s <= t)
        want = np.stack([_plain_sector_minima(scans[max(t - k, first)], beams) for k in (3, 6)])
        got = lay.decode(o, "scan_memory").reshape(2, -1)
        np.testing.assert_allclose(got, want, atol=1e-5, err_msg=f"step {t}")
    for t, final in finals.items():  # the ended episode's: its scans before step t
        first = max(s for s in starts if s < t)
        want = np.stack([_plain_sector_minima(scans[max(t - k, first)], beams) for k in (3, 6)])
        np.testing.assert_allclose(lay.decode(final, "scan_memory").reshape(2, -1), want, atol=1e-5)
