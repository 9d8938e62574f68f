"""The LiDAR velocity limiter (`mjxnav.sim.safety`, PX4-style Collision Prevention): against a plain
loop on fresh random scans, its guarantees, and its effect in NavEnv."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxnav.sim import safety
from mjxnav.config import CollisionPreventionConfig, ConfigError, EnvConfig, LidarConfig
from mjxnav.task.env import NavEnv
from mjxnav.cli.evaluate import parse_collision_prevention
from mjxnav.evaluation.trials import run_trials, scenario_layouts

LIDAR = LidarConfig()
ON = CollisionPreventionConfig(dist_m=0.28)
HAND = CollisionPreventionConfig(dist_m=0.32, delay_s=0.4)  # round numbers below


def loop_reference(cfg, lidar, command, ranges, yaw, velocity):
    """One vehicle, float64, written out beam by beam from the module docstring."""
    n = lidar.num_beams
    fov = math.radians(lidar.fov_deg)
    u = [(math.cos(yaw - fov / 2 + i * fov / (n - 1)), math.sin(yaw - fov / 2 + i * fov / (n - 1)))
         for i in range(n)]
    limit = []
    for r, (ux, uy) in zip(ranges, u):
        closing = max(ux * velocity[0] + uy * velocity[1], 0.0)
        d = max(r - cfg.dist_m - cfg.delay_s * closing, 0.0)
        limit.append(min(cfg.gain_per_s * d, math.sqrt(2 * cfg.accel_mps2 * d))
                     if r < lidar.range_m else math.inf)
    cx, cy = float(command[0]), float(command[1])
    for _ in range(cfg.iterations):
        worst, most = 0, -math.inf
        for i in range(n):
            e = u[i][0] * cx + u[i][1] * cy - limit[i]
            if e > most:
                worst, most = i, e
        if most > 0:
            cx, cy = cx - most * u[worst][0], cy - most * u[worst][1]
    scale = 1.0
    for i in range(n):
        toward = u[i][0] * cx + u[i][1] * cy
        if toward > limit[i] + safety.SLACK_MPS:
            scale = min(scale, limit[i] / toward)
    return np.array([cx, cy]) * max(scale, 0.0)


def random_scans(rng, batch, lidar=LIDAR):
    """Scans with an obstacle somewhere near in most of them, nothing in range in some beams."""
    ranges = rng.uniform(0.1, lidar.range_m, (batch, lidar.num_beams))
    ranges[rng.uniform(size=ranges.shape) < 0.3] = lidar.range_m
    far = rng.uniform(size=batch) < 0.2  # some scans far from everything
    ranges[far] = np.maximum(ranges[far], 3.5)
    return ranges


@pytest.mark.parametrize("iterations", [0, 1, 3])
def test_limit_command_matches_a_plain_loop_in_jax_and_numpy(fresh_seed, iterations):
    rng = np.random.default_rng(fresh_seed)
    cfg = dataclasses.replace(ON, dist_m=float(rng.uniform(0.2, 0.6)),
                              delay_s=float(rng.uniform(0.0, 0.5)), iterations=iterations)
    batch = 12
    ranges = random_scans(rng, batch)
    yaw = rng.uniform(-np.pi, np.pi, batch)
    command = rng.uniform(-3, 3, (batch, 2))
    velocity = rng.uniform(-3, 3, (batch, 2))
    want = np.stack([loop_reference(cfg, LIDAR, command[i], ranges[i], yaw[i], velocity[i])
                     for i in range(batch)])
    got_np = safety.limit_command(cfg, LIDAR, command, ranges, yaw, velocity, np)
    got_jax = jax.jit(lambda *a: safety.limit_command(cfg, LIDAR, *a, jnp))(
        *(jnp.asarray(x, jnp.float32) for x in (command, ranges, yaw, velocity)))
    np.testing.assert_allclose(got_np, want, atol=1e-9)
    np.testing.assert_allclose(np.asarray(got_jax), want, atol=2e-4)
    assert not np.allclose(want, command), "some commands must have been limited"


def test_the_limited_command_keeps_every_limit_and_passes_free_commands(fresh_seed):
    rng = np.random.default_rng(fresh_seed)
    batch = 64
    ranges = random_scans(rng, batch)
    yaw = rng.uniform(-np.pi, np.pi, batch)
    command = rng.uniform(-3, 3, (batch, 2))
    velocity = rng.uniform(-3, 3, (batch, 2))
    out = safety.limit_command(ON, LIDAR, command, ranges, yaw, velocity, np)
    directions = safety.beam_directions(LIDAR, yaw, np)
    toward = np.einsum("bnk,bk->bn", directions, out)
    closing = np.einsum("bnk,bk->bn", directions, velocity)
    limits = safety.speed_limits(ON, LIDAR, ranges, closing, np)
    assert np.all(toward <= limits + safety.SLACK_MPS + 1e-9)
    assert np.all(np.linalg.norm(out, axis=-1) <= np.linalg.norm(command, axis=-1) + 1e-9)
    # Nothing in range: the command passes unchanged; so does everything with the limiter off.
    empty = np.full_like(ranges, LIDAR.range_m)
    np.testing.assert_array_equal(
        safety.limit_command(ON, LIDAR, command, empty, yaw, velocity, np), command)
    off = CollisionPreventionConfig()
    assert safety.limit_command(off, LIDAR, command, ranges, yaw, velocity, np) is command


def test_hand_computed_limits_and_a_wall_ahead():
    """A wall 1.32 m ahead (dist_m 0.32: 1 m left): the limit is min(3 * 1, sqrt(2 * 4 * 1)) =
    2.83 m/s, and a 3 m/s command straight at it is cut to that."""
    n = LIDAR.num_beams
    fov = math.radians(LIDAR.fov_deg)
    angles = -fov / 2 + np.arange(n) * fov / (n - 1)

    def plane(distance):  # the ranges of the wall x = distance, the vehicle at yaw 0
        cos = np.cos(angles)
        return np.minimum(np.where(cos > 1e-6, distance / np.maximum(cos, 1e-6), np.inf),
                          LIDAR.range_m)

    hover = np.zeros(2)
    limits = safety.speed_limits(HAND, LIDAR, plane(1.32), 0.0, np)
    assert limits[n // 2] == pytest.approx(math.sqrt(8.0))
    ahead = safety.limit_command(HAND, LIDAR, np.array([3.0, 0.0]), plane(1.32), 0.0, hover, np)
    np.testing.assert_allclose(ahead, [math.sqrt(8.0), 0.0], atol=1e-9)
    # Flying at it at 1.25 m/s: 0.4 s of delay leaves 0.5 m, min(1.5, 2) = 1.5 m/s.
    moving = safety.limit_command(HAND, LIDAR, np.array([3.0, 0.0]), plane(1.32), 0.0,
                                  np.array([1.25, 0.0]), np)
    np.testing.assert_allclose(moving, [1.5, 0.0], atol=1e-9)
    # 0.6 m from a wall (outside dist_m): a command along it keeps most of its speed and
    # gains none toward the wall; a diagonal one keeps its part along the wall.
    along = safety.limit_command(HAND, LIDAR, np.array([0.0, 2.5]), plane(0.6), 0.0, hover, np)
    assert along[0] <= 0.0 and along[1] > 2.0
    diagonal = safety.limit_command(HAND, LIDAR, np.array([2.0, 2.0]), plane(0.6), 0.0, hover, np)
    assert diagonal[0] < 1.0 and diagonal[1] > 1.0
    # Within dist_m of it, nothing may close on it.
    for command in ([2.0, 0.0], [2.0, 2.0]):
        assert safety.limit_command(HAND, LIDAR, np.array(command), plane(0.3), 0.0, hover,
                                     np)[0] <= safety.SLACK_MPS


@dataclasses.dataclass(frozen=True)
class Constant:
    """An `mjxnav.evaluate.Actor` that always commands `action`."""

    action: tuple

    def init(self, params, layouts, obs):
        return ()

    def act(self, params, carry, obs, info, key):
        return jnp.tile(jnp.asarray(self.action, jnp.float32), (obs.shape[0], 1)), carry


@pytest.mark.slow
def test_collision_prevention_stops_the_vehicle_short_of_a_wall():
    """NavEnv in fresh 6x6 layouts under a constant full command sideways (-y, inside the
    LiDAR's view): without the limiter every vehicle hits the enclosure, with it none does, and
    each stops short of the wall, clear of it, and stays."""
    base = EnvConfig(scenario="6x6", backend="rigid", episode_steps=250)
    layouts = scenario_layouts("6x6", 3, int(np.random.default_rng().integers(1000)), base.arena)
    out = {}
    for name, cp in (("off", CollisionPreventionConfig()), ("on", ON)):
        env = NavEnv(dataclasses.replace(base, collision_prevention=cp))
        out[name] = run_trials(Constant((0.0, -1.0)), env, layouts).outcome
    assert np.all(np.asarray(out["off"]["collision"]) > 0)
    on = {k: np.asarray(v) for k, v in out["on"].items()}
    assert np.all(on["collision"] == 0)
    assert np.all(on["min_clearance_m"] > 0.0)
    assert np.all(on["length"] == base.episode_steps)  # it flew the whole episode


def test_bad_settings_get_one_line_errors():
    with pytest.raises(ConfigError, match="collision_prevention.dist_m"):
        EnvConfig(collision_prevention=CollisionPreventionConfig(dist_m=5.0))
    with pytest.raises(ConfigError, match="collision_prevention.accel_mps2"):
        EnvConfig(collision_prevention=CollisionPreventionConfig(dist_m=0.3, accel_mps2=0.0))
    with pytest.raises(ConfigError, match="collision_prevention.iterations"):
        EnvConfig(collision_prevention=CollisionPreventionConfig(iterations=17))
    assert parse_collision_prevention("off") == CollisionPreventionConfig()
    assert parse_collision_prevention("0.4") == CollisionPreventionConfig(dist_m=0.4)
    assert parse_collision_prevention("0.3:0.2") == CollisionPreventionConfig(dist_m=0.3, delay_s=0.2)
    assert parse_collision_prevention(None) is None
    for bad in ("-1", "nan", "5", "near", "0.3:3", "0.3:x", "0.3:-1"):
        with pytest.raises(ValueError, match="--collision-prevention"):
            parse_collision_prevention(bad)


def test_a_projection_onto_a_zero_limit_keeps_the_rest_in_float32(fresh_seed):
    """One beam sees an obstacle within dist_m (its limit is 0), nothing else is in range: the
    command loses its speed toward that beam and keeps the rest. In float32 the projection
    leaves a rounding residue toward the beam; the final scaling must not read it as a
    violation (that zeroed the whole command)."""
    rng = np.random.default_rng(fresh_seed)
    batch = 512
    beam = rng.integers(0, LIDAR.num_beams, batch)
    ranges = np.full((batch, LIDAR.num_beams), LIDAR.range_m)
    ranges[np.arange(batch), beam] = rng.uniform(0.05, ON.dist_m, batch)
    yaw = rng.uniform(-np.pi, np.pi, batch)
    u = safety.beam_directions(LIDAR, yaw, np)[np.arange(batch), beam]  # (batch, 2)
    side = np.stack([-u[:, 1], u[:, 0]], axis=-1) * rng.uniform(-3, 3, (batch, 1))
    command = u * rng.uniform(0.1, 3, (batch, 1)) + side
    got = jax.jit(lambda *a: safety.limit_command(ON, LIDAR, *a, jnp))(
        *(jnp.asarray(x, jnp.float32) for x in (command, ranges, yaw, np.zeros((batch, 2)))))
    np.testing.assert_allclose(np.asarray(got), side, atol=1e-4)
