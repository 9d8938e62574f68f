"""Domain randomization: per-episode perturbations of the sensor, timing, vehicle and estimate.

Every perturbation is configured in one place, `EnvConfig.randomization`
(`mjxnav.config.RandomizationConfig`, all off by default), and lives here as pure functions
that `mjxnav.task.env.NavEnv` composes into its step when (and only when) some range is on:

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
import numpy as np
from flax import struct

from mjxnav.config import LidarConfig, RandomizationConfig
from mjxnav.sim import rotations
from mjxnav.sim.lidar import beam_angles
from mjxnav.sim.lidar import scan as _lidar_scan
from mjxnav.sim.quadrotor import Disturbance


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


class _Uniforms:
    """Values from one batch of uniform draws, handed out in order: one PRNG call per draw
    instead of one per field (each call is a threefry hash that XLA compiles anew)."""

    def __init__(self, key, count: int):
        self._u = jax.random.uniform(key, (count,), jnp.float32)
        self._next = 0

    def unit(self) -> jax.Array:
        if self._next == self._u.shape[0]:
            raise ValueError("_Uniforms: more values taken than drawn")
        self._next += 1
        return self._u[self._next - 1]

    def range(self, pair) -> jax.Array:
        # Always takes a value, so each field's draw is the same whatever the other ranges.
        low, high = (float(x) for x in pair)
        u = self.unit()
        return low + (high - low) * u if high > low else jnp.float32(low)

    def signed(self, pair) -> jax.Array:
        """A magnitude from `pair` with a random sign."""
        return self.range(pair) * jnp.where(self.unit() < 0.5, -1.0, 1.0)

    def planar(self, pair) -> jax.Array:
        """A horizontal vector (2,) of magnitude from `pair` in a random direction."""
        magnitude, angle = self.range(pair), 2 * math.pi * self.unit()
        return magnitude * jnp.stack([jnp.cos(angle), jnp.sin(angle)])

    def integer(self, pair) -> jax.Array:
        low, high = (int(x) for x in pair)
        return jnp.minimum(low + jnp.floor(self.unit() * (high - low + 1)), high).astype(jnp.int32)


def draw(key: jax.Array, config: RandomizationConfig) -> Perturbation:
    """One episode's perturbation, each value uniform in its configured range."""
    c = config
    u = _Uniforms(key, 22)
    rad = math.pi / 180.0
    return Perturbation(
        lidar_noise_m=u.range(c.lidar_noise),
        lidar_noise_frac=u.range(c.lidar_noise_frac),
        lidar_dropout=u.range(c.lidar_dropout),
        lidar_offset_rad=u.signed(c.lidar_offset_deg) * rad,
        obs_latency=u.integer(c.obs_latency),
        action_latency=u.integer(c.action_latency),
        mass_scale=1.0 + u.range(c.mass),
        thrust_scale=1.0 + u.range(c.thrust),
        motor_tau_scale=1.0 + u.range(c.motor_tau),
        wind_mps=u.planar(c.wind),
        gust_std_mps=u.range(c.gust),
        yaw_offset_rad=u.signed(c.yaw_offset_deg) * rad,
        start_velocity_mps=u.planar(c.start_speed),
        pos_noise_m=u.range(c.pos_noise),
        vel_noise_mps=u.range(c.vel_noise),
        pos_bias_m=u.range(c.pos_bias),
        vel_bias_mps=u.range(c.vel_bias),
    )


def nominal() -> Perturbation:
    """The perturbation that changes nothing (what `draw` gives for an all-off config)."""
    zero, one, zeros2 = np.float32(0.0), np.float32(1.0), np.zeros(2, np.float32)
    return Perturbation(
        lidar_noise_m=zero, lidar_noise_frac=zero, lidar_dropout=zero, lidar_offset_rad=zero,
        obs_latency=np.int32(0), action_latency=np.int32(0), mass_scale=one, thrust_scale=one,
        motor_tau_scale=one, wind_mps=zeros2, gust_std_mps=zero, yaw_offset_rad=zero,
        start_velocity_mps=zeros2, pos_noise_m=zero, vel_noise_mps=zero, pos_bias_m=zero,
        vel_bias_mps=zero)


def start(key: jax.Array, p: Perturbation, config: RandomizationConfig, sensed_size: int) -> Processes:
    """The processes at an episode's start: gust and biases drawn from their stationary
    distributions, fresh estimate noise, empty latency pipelines (zero observations, which
    `delay_observation` replaces by the first one, and zero actions: hover)."""
    n = jax.random.normal(key, (5, 2), jnp.float32)  # gust, 2 biases, 2 noises
    pos_bias, vel_bias = p.pos_bias_m * n[1], p.vel_bias_mps * n[2]
    return Processes(
        gust_mps=p.gust_std_mps * n[0],
        pos_bias_m=pos_bias,
        vel_bias_mps=vel_bias,
        pos_error_m=pos_bias + p.pos_noise_m * n[3],
        vel_error_mps=vel_bias + p.vel_noise_mps * n[4],
        obs_history=jnp.zeros((config.obs_latency[1] + 1, sensed_size), jnp.float32),
        action_history=jnp.zeros((config.action_latency[1] + 1, 2), jnp.float32),
    )


def _gauss_markov(x, std, decay, noise):
    """One step of x' = a x + sqrt(1 - a^2) std n: stationary std `std`, correlation a per step."""
    return decay * x + math.sqrt(1.0 - decay * decay) * std * noise


def advance(key: jax.Array, proc: Processes, p: Perturbation, config: RandomizationConfig,
            dt_s: float) -> Processes:
    """The processes one control step of dt_s later (latency pipelines untouched)."""
    n = jax.random.normal(key, (5, 2), jnp.float32)
    gust_decay = math.exp(-dt_s / config.gust_time_constant_s)
    bias_decay = math.exp(-dt_s / config.bias_time_constant_s)
    pos_bias = _gauss_markov(proc.pos_bias_m, p.pos_bias_m, bias_decay, n[1])
    vel_bias = _gauss_markov(proc.vel_bias_mps, p.vel_bias_mps, bias_decay, n[2])
    return proc.replace(
        gust_mps=_gauss_markov(proc.gust_mps, p.gust_std_mps, gust_decay, n[0]),
        pos_bias_m=pos_bias,
        vel_bias_mps=vel_bias,
        pos_error_m=pos_bias + p.pos_noise_m * n[3],
        vel_error_mps=vel_bias + p.vel_noise_mps * n[4],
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
    world = jax.vmap(lambda v: rotations.quat_rotate(rotations.quat_normalize(quat), v))(body)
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
    # One PRNG call for both: the second row's normal turned uniform by its CDF.
    n = jax.random.normal(key, (2,) + ranges.shape, jnp.float32)
    std = p.lidar_noise_m + p.lidar_noise_frac * ranges
    noisy = jnp.clip(ranges + std * n[0], 0.0, range_m)
    ranges = jnp.where(ranges < range_m, noisy, ranges)
    dropped = jax.scipy.special.ndtr(n[1]) < p.lidar_dropout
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


# ------------------------------------------------------------------ the stage NavEnv runs
# Chosen once, at build time (`stage(config)`): `Nominal` when every range is off, whose every
# method is the identity and whose per-episode state is empty, so the nominal step is the
# paper's program untouched; `Randomized` otherwise. NavEnv's step calls the same methods either
# way, with no branch on whether randomization is on.


@struct.dataclass
class Episode:
    """Randomization's state of one episode: its draw and its running processes."""

    perturbation: Perturbation
    processes: Processes


class Nominal:
    """Randomization off: nothing drawn, nothing perturbed, an empty per-episode state `()`."""

    enabled = False

    def begin(self, key: jax.Array, sensed_size: int, perturbation: Perturbation | None = None):
        """(state, start yaw offset rad, start velocity (3,) m/s) of a new episode."""
        if perturbation is not None:
            raise ValueError("a perturbation needs env.randomization on (some range nonzero)")
        return (), jnp.float32(0.0), None

    def delay_action(self, state, action: jax.Array):
        return state, action

    def disturbance(self, state, mass_kg) -> Disturbance | None:
        return None

    def advance(self, key: jax.Array, state, dt_s: float):
        return state

    def delay_observation(self, state, obs: jax.Array, fresh, sensed_size: int):
        return state, obs

    def last_sensed(self, state, obs: jax.Array) -> jax.Array:
        """The newest sensed observation before this step, undelayed: `obs` itself."""
        return obs

    def estimate(self, state, position: jax.Array, velocity: jax.Array):
        return position, velocity

    def scan(self, state, layout, position: jax.Array, quat: jax.Array, yaw: jax.Array,
             key: jax.Array, lidar_config: LidarConfig) -> jax.Array:
        return _lidar_scan(layout, position[:2], yaw, lidar_config, key)


class Randomized:
    """Randomization on (`RandomizationConfig.enabled`): one draw per episode and the
    processes of the module docstring, run through every method."""

    enabled = True

    def __init__(self, config: RandomizationConfig):
        self.config = config

    def begin(self, key: jax.Array, sensed_size: int, perturbation: Perturbation | None = None):
        """(state, start yaw offset rad, start velocity (3,) m/s) of a new episode: `perturbation`
        if given, else a fresh draw."""
        k_draw, k_start = jax.random.split(jax.random.fold_in(key, 1))
        p = draw(k_draw, self.config) if perturbation is None else perturbation
        velocity = jnp.concatenate([p.start_velocity_mps, jnp.zeros(1, jnp.float32)])
        return (Episode(perturbation=p, processes=start(k_start, p, self.config, sensed_size)),
                p.yaw_offset_rad, velocity)

    def delay_action(self, state: Episode, action: jax.Array):
        proc, flown = delay_action(state.processes, state.perturbation, action)
        return state.replace(processes=proc), flown

    def disturbance(self, state: Episode, mass_kg) -> Disturbance:
        return disturbance(state.perturbation, state.processes, self.config, mass_kg)

    def advance(self, key: jax.Array, state: Episode, dt_s: float) -> Episode:
        return state.replace(processes=advance(jax.random.fold_in(key, 1), state.processes,
                                               state.perturbation, self.config, dt_s))

    def delay_observation(self, state: Episode, obs: jax.Array, fresh, sensed_size: int):
        """The sensed part (the first `sensed_size` values) lags; the previous action is current."""
        proc, sensed = delay_observation(state.processes, state.perturbation, obs[:sensed_size],
                                         fresh)
        return state.replace(processes=proc), jnp.concatenate([sensed, obs[sensed_size:]])

    def last_sensed(self, state: Episode, obs: jax.Array) -> jax.Array:
        return state.processes.obs_history[0]

    def estimate(self, state: Episode, position: jax.Array, velocity: jax.Array):
        return estimate(position, velocity, state.processes)

    def scan(self, state: Episode, layout, position: jax.Array, quat: jax.Array, yaw: jax.Array,
             key: jax.Array, lidar_config: LidarConfig) -> jax.Array:
        p = state.perturbation
        ranges = _lidar_scan(layout, position[:2], scan_yaw(yaw, p), lidar_config, key)
        if self.config.lidar_ground_hits:
            ranges = ground_hits(ranges, quat, position[2], p, lidar_config)
        return corrupt_scan(ranges, jax.random.fold_in(key, 1), p, lidar_config)


def stage(config: RandomizationConfig) -> Nominal | Randomized:
    """The randomization stage of a config: `Randomized(config)` if any range is on, else
    `Nominal()`."""
    return Randomized(config) if config.enabled else Nominal()
