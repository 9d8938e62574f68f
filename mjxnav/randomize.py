"""Domain randomization: per-episode perturbations of the sensor, timing, vehicle and estimate.

Every perturbation is configured in one place, `EnvConfig.randomization`
(`mjxnav.config.RandomizationConfig`, all off by default), and lives here as pure functions
that `mjxnav.env.NavEnv` composes into its step when (and only when) some range is on:

- `draw(key, config) -> Perturbation`: one episode's values, drawn at every reset (`nominal()`
  changes nothing);
- `start(key, p, config, sensed_size) -> Processes`: the state of the per-step random
  processes (gust, estimate biases, latency pipelines) at the start of an episode, and
  `advance` to move them on by one control step;
- `disturbance` turns both into the `quadrotor.Disturbance` the physics and controller take;
- `corrupt_scan`, `estimate`, `delay_action`, `delay_observation` perturb what the policy sees
  and what it sends.

What each does (units as in `RandomizationConfig`):

- LiDAR: Gaussian range noise of std `lidar_noise + lidar_noise_frac * r` on the beams that
  return (maximum-range beams stay there), clipped to [0, range_m]; each beam drops out with
  probability `lidar_dropout` and reads range_m; the whole fan is turned by a constant
  `lidar_offset_deg`; optionally (`lidar_ground_hits`) beams that a tilted vehicle points down
  hit the floor, and the walls' ranges stretch by 1 / cos(elevation).
- Timing: the sensed observation (goal offset, velocity, ranges) is the one of
  `obs_latency` steps ago (the previous-action part is the policy's own, current); the
  controller flies the action of `action_latency` steps ago.
- Vehicle: mass, thrust coefficient and motor time constant scaled by 1 + the drawn change;
  wind = a constant of drawn speed in a random direction + a Gauss-Markov gust, pushing with
  mass * wind_drag_per_s * wind (the drag that the air speed adds; the still-air drag of the
  airframe is not modelled, as in the nominal model); a start heading offset and a start
  velocity.
- State estimate (what the policy's goal offset and velocity, and the controller's velocity
  loop, read): white noise plus a slow Gauss-Markov bias on horizontal position and velocity.
  Altitude and attitude stay exact.

All single-environment code (vmap it), jittable, with no Python branch on traced values.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct

from mjxnav import control
from mjxnav.lidar import beam_angles
from mjxnav.config import LidarConfig, RandomizationConfig
from mjxnav.quadrotor import Disturbance


@struct.dataclass
class Perturbation:
    """One episode's draw of every perturbation (scalars unless noted)."""

    lidar_noise_m: jax.Array  # () std of additive range noise
    lidar_noise_frac: jax.Array  # () std of range-proportional noise, per m of range
    lidar_dropout: jax.Array  # () per-beam dropout probability
    lidar_offset_rad: jax.Array  # () angular offset of the scan
    obs_latency: jax.Array  # () int32 control steps
    action_latency: jax.Array  # () int32 control steps
    mass_scale: jax.Array  # () actual / modelled mass
    thrust_scale: jax.Array  # () actual / modelled thrust coefficient
    motor_tau_scale: jax.Array  # () actual / modelled motor time constant
    wind_mps: jax.Array  # (2,) constant horizontal wind, world
    gust_std_mps: jax.Array  # () std of the gust process per axis
    yaw_offset_rad: jax.Array  # () start heading offset
    start_velocity_mps: jax.Array  # (2,) horizontal start velocity, world
    pos_noise_m: jax.Array  # () std of position-estimate noise per axis
    vel_noise_mps: jax.Array  # () std of velocity-estimate noise per axis
    pos_bias_m: jax.Array  # () stationary std of the position-estimate bias per axis
    vel_bias_mps: jax.Array  # () stationary std of the velocity-estimate bias per axis


@struct.dataclass
class Processes:
    """The per-step random processes of one episode. S = sensed observation size, K and L the
    most observation and action latency the config allows."""

    gust_mps: jax.Array  # (2,) gust component of the wind, world
    pos_bias_m: jax.Array  # (2,) slow bias of the position estimate
    vel_bias_mps: jax.Array  # (2,) slow bias of the velocity estimate
    pos_error_m: jax.Array  # (2,) current position-estimate error (bias + noise)
    vel_error_mps: jax.Array  # (2,) current velocity-estimate error (bias + noise)
    obs_history: jax.Array  # (K + 1, S) sensed observations, newest first
    action_history: jax.Array  # (L + 1, 2) actions, newest first


def _uniform(key, pair):
    low, high = (float(x) for x in pair)
    return jax.random.uniform(key, (), jnp.float32, low, high) if high > low else jnp.float32(low)


def _signed(key, pair):
    """A magnitude from `pair` with a random sign."""
    k_mag, k_sign = jax.random.split(key)
    return _uniform(k_mag, pair) * jnp.where(jax.random.bernoulli(k_sign), 1.0, -1.0)


def _planar(key, pair):
    """A horizontal vector (2,) of magnitude from `pair` in a random direction."""
    k_mag, k_dir = jax.random.split(key)
    angle = jax.random.uniform(k_dir, (), jnp.float32, 0.0, 2 * math.pi)
    return _uniform(k_mag, pair) * jnp.stack([jnp.cos(angle), jnp.sin(angle)])


def _integer(key, pair):
    low, high = (int(x) for x in pair)
    return jax.random.randint(key, (), low, high + 1, jnp.int32)


def draw(key: jax.Array, config: RandomizationConfig) -> Perturbation:
    """One episode's perturbation, each value uniform in its configured range."""
    c = config
    k = iter(jax.random.split(key, 17))
    rad = math.pi / 180.0
    return Perturbation(
        lidar_noise_m=_uniform(next(k), c.lidar_noise),
        lidar_noise_frac=_uniform(next(k), c.lidar_noise_frac),
        lidar_dropout=_uniform(next(k), c.lidar_dropout),
        lidar_offset_rad=_signed(next(k), c.lidar_offset_deg) * rad,
        obs_latency=_integer(next(k), c.obs_latency),
        action_latency=_integer(next(k), c.action_latency),
        mass_scale=1.0 + _uniform(next(k), c.mass),
        thrust_scale=1.0 + _uniform(next(k), c.thrust),
        motor_tau_scale=1.0 + _uniform(next(k), c.motor_tau),
        wind_mps=_planar(next(k), c.wind),
        gust_std_mps=_uniform(next(k), c.gust),
        yaw_offset_rad=_signed(next(k), c.yaw_offset_deg) * rad,
        start_velocity_mps=_planar(next(k), c.start_speed),
        pos_noise_m=_uniform(next(k), c.pos_noise),
        vel_noise_mps=_uniform(next(k), c.vel_noise),
        pos_bias_m=_uniform(next(k), c.pos_bias),
        vel_bias_mps=_uniform(next(k), c.vel_bias),
    )


def nominal() -> Perturbation:
    """The perturbation that changes nothing (what `draw` gives for an all-off config)."""
    return draw(jax.random.PRNGKey(0), RandomizationConfig())


def _normal2(key):
    return jax.random.normal(key, (2,), jnp.float32)


def start(key: jax.Array, p: Perturbation, config: RandomizationConfig, sensed_size: int) -> Processes:
    """The processes at an episode's start: gust and biases drawn from their stationary
    distributions, fresh estimate noise, empty latency pipelines (zero observations, which
    `delay_observation` replaces by the first one, and zero actions: hover)."""
    k_gust, k_pos, k_vel, k_noise = jax.random.split(key, 4)
    pos_bias = p.pos_bias_m * _normal2(k_pos)
    vel_bias = p.vel_bias_mps * _normal2(k_vel)
    k_pn, k_vn = jax.random.split(k_noise)
    return Processes(
        gust_mps=p.gust_std_mps * _normal2(k_gust),
        pos_bias_m=pos_bias,
        vel_bias_mps=vel_bias,
        pos_error_m=pos_bias + p.pos_noise_m * _normal2(k_pn),
        vel_error_mps=vel_bias + p.vel_noise_mps * _normal2(k_vn),
        obs_history=jnp.zeros((config.obs_latency[1] + 1, sensed_size), jnp.float32),
        action_history=jnp.zeros((config.action_latency[1] + 1, 2), jnp.float32),
    )


def _gauss_markov(key, x, std, decay):
    """One step of x' = a x + sqrt(1 - a^2) std n: stationary std `std`, correlation a per step."""
    return decay * x + jnp.sqrt(1.0 - decay * decay) * std * _normal2(key)


def advance(key: jax.Array, proc: Processes, p: Perturbation, config: RandomizationConfig,
            dt_s: float) -> Processes:
    """The processes one control step of dt_s later (latency pipelines untouched)."""
    k_gust, k_pos, k_vel, k_pn, k_vn = jax.random.split(key, 5)
    gust_decay = math.exp(-dt_s / config.gust_time_constant_s)
    bias_decay = math.exp(-dt_s / config.bias_time_constant_s)
    pos_bias = _gauss_markov(k_pos, proc.pos_bias_m, p.pos_bias_m, bias_decay)
    vel_bias = _gauss_markov(k_vel, proc.vel_bias_mps, p.vel_bias_mps, bias_decay)
    return proc.replace(
        gust_mps=_gauss_markov(k_gust, proc.gust_mps, p.gust_std_mps, gust_decay),
        pos_bias_m=pos_bias,
        vel_bias_mps=vel_bias,
        pos_error_m=pos_bias + p.pos_noise_m * _normal2(k_pn),
        vel_error_mps=vel_bias + p.vel_noise_mps * _normal2(k_vn),
    )


def wind_mps(p: Perturbation, proc: Processes) -> jax.Array:
    """The horizontal wind (2,) m/s world: constant plus gust."""
    return p.wind_mps + proc.gust_mps


def disturbance(p: Perturbation, proc: Processes, config: RandomizationConfig,
                mass_kg: jax.Array) -> Disturbance:
    """What the vehicle meets over the next control period: its scaled parameters, the wind's
    force mass_kg * wind_drag_per_s * wind (mass_kg: the modelled mass; drag is aerodynamic),
    and the velocity-estimate error its velocity loop reads."""
    zero = jnp.zeros((1,), jnp.float32)
    force = mass_kg * config.wind_drag_per_s * wind_mps(p, proc)
    return Disturbance(
        mass_scale=p.mass_scale, thrust_scale=p.thrust_scale, motor_tau_scale=p.motor_tau_scale,
        force_n=jnp.concatenate([force, zero]),
        velocity_error_mps=jnp.concatenate([proc.vel_error_mps, zero]),
    )


def estimate(position: jax.Array, velocity: jax.Array, proc: Processes):
    """The state estimate (position (3,), velocity (3,)): the horizontal parts with the
    current estimate errors added, altitude and vertical velocity exact."""
    zero = jnp.zeros((1,), jnp.float32)
    return (position + jnp.concatenate([proc.pos_error_m, zero]),
            velocity + jnp.concatenate([proc.vel_error_mps, zero]))


def scan_yaw(yaw: jax.Array, p: Perturbation) -> jax.Array:
    """The heading the scan's fan is laid out from: the body's, turned by the mounting offset."""
    return yaw + p.lidar_offset_rad


def ground_hits(ranges: jax.Array, quat: jax.Array, altitude_m: jax.Array, p: Perturbation,
                lidar_config: LidarConfig) -> jax.Array:
    """Ranges (num_beams,) of a scan plane tilted with the body: a beam pointing down at
    depression d hits the floor at altitude / sin d; a wall at horizontal range r is met after
    r / cos(elevation). Both clipped to range_m; a level vehicle sees the ranges unchanged."""
    fan = beam_angles(lidar_config) + p.lidar_offset_rad
    body = jnp.stack([jnp.cos(fan), jnp.sin(fan), jnp.zeros_like(fan)], axis=-1)  # (N, 3)
    world = jax.vmap(lambda v: control.quat_rotate(control.quat_normalize(quat), v))(body)
    down = jnp.maximum(-world[:, 2], 0.0)
    horizontal = jnp.sqrt(jnp.maximum(1.0 - world[:, 2] ** 2, 1e-12))
    range_m = lidar_config.range_m
    walls = jnp.where(ranges < range_m, ranges / horizontal, range_m)
    floor = jnp.where(down > 1e-6, jnp.maximum(altitude_m, 0.0) / jnp.maximum(down, 1e-6), jnp.inf)
    return jnp.minimum(jnp.minimum(walls, floor), range_m)


def corrupt_scan(ranges: jax.Array, key: jax.Array, p: Perturbation,
                 lidar_config: LidarConfig) -> jax.Array:
    """Range noise and dropout on a scan (num_beams,) m: see the module docstring."""
    range_m = lidar_config.range_m
    k_noise, k_drop = jax.random.split(key)
    std = p.lidar_noise_m + p.lidar_noise_frac * ranges
    noisy = jnp.clip(ranges + std * jax.random.normal(k_noise, ranges.shape), 0.0, range_m)
    ranges = jnp.where(ranges < range_m, noisy, ranges)
    dropped = jax.random.uniform(k_drop, ranges.shape) < p.lidar_dropout
    return jnp.where(dropped, range_m, ranges)


def delay_action(proc: Processes, p: Perturbation, action: jax.Array):
    """(processes, the action (2,) the controller flies now): `action` enters the pipeline and
    the one of `action_latency` steps ago leaves it."""
    history = jnp.concatenate([action[None], proc.action_history[:-1]])
    return proc.replace(action_history=history), history[p.action_latency]


def delay_observation(proc: Processes, p: Perturbation, sensed: jax.Array, fresh: jax.Array):
    """(processes, the sensed observation (S,) the policy gets now): `sensed` enters the
    pipeline (at an episode's first step, `fresh`, it fills it: there is nothing older) and
    the one of `obs_latency` steps ago leaves it."""
    pushed = jnp.concatenate([sensed[None], proc.obs_history[:-1]])
    history = jnp.where(fresh, jnp.broadcast_to(sensed, pushed.shape), pushed)
    return proc.replace(obs_history=history), history[p.obs_latency]
