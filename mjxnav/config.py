"""Typed, frozen configuration for every part of mjxnav, with presets and validation.

One source of truth for defaults: each field's default lives here, once. Presets are functions
that build a fresh config (`preset("gpu")`); the CLI (`python -m mjxnav.train`) overrides any
field with `--section.field value`. `validate(config)` raises a `ConfigError` (a `ValueError`)
whose one-line message names the field and the allowed range.

Where a value comes from the paper (docs/sources.md, Tables 1-2) or from PX4 / the Iris model
(docs/sources.md), the field's docstring says so.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import typing
from dataclasses import dataclass, field
from typing import Any, Literal

from mjxnav import scenarios

class ConfigError(ValueError):
    """An out-of-range or unknown configuration value; the message names the field."""


Backend = Literal["mjx", "rigid"]
"""Physics backend: `mjx` steps `mujoco.mjx` (the reference); `rigid` is a hand-written free
rigid body that reproduces MJX's Euler step for this contact-free vehicle, much faster."""

ObsFrame = Literal["world", "heading"]
"""Frame of the policy's goal offset, velocity and action (`EnvConfig.obs_frame`; the same list
as `mjxnav.observation.FRAMES`)."""


@dataclass(frozen=True)
class ArenaConfig:
    """Procedural arenas: capacity of the compiled model and the randomized environment."""

    max_walls: int = 8
    """Wall-box slots in the compiled model; every layout has exactly this many (some parked)."""
    max_cylinders: int = 8
    """Cylinder slots in the compiled model."""
    wall_thickness_m: float = 0.2
    """Thickness of enclosure and interior walls."""
    wall_height_m: float = 2.5
    """Height of walls and cylinders (they must cross the flight height)."""
    cylinder_radius_m: float = 0.3
    """Radius of random cylinders (Table 3: obstacles r = 0.3 m)."""
    vehicle_radius_m: float = 0.25
    """Radius of the vehicle's collision footprint (the vehicle is about 0.45 m x 0.45 m)."""
    interior_wall_x_m: float = 1.0
    """x of the interior wall in the fixed arenas (Figure 7)."""
    gap_y_m: tuple[float, float] = (0.5, 2.0)
    """y extent of the opening in the fixed arenas' interior wall (Figure 7)."""
    open_span_m: float = 6.0
    """Length of the interior wall and side of the start/goal region in the open arena."""
    open_bounds_m: float = 20.0
    """Side of the square flight region of the open arena; leaving it counts as a collision."""
    random_size_range_m: tuple[float, float] = (6.0, 12.0)
    """Range of each side of the randomized enclosure (Figure 10), sampled independently."""
    random_gap_width_range_m: tuple[float, float] = (1.0, 2.0)
    """Range of the gap width in the randomized environment's interior wall."""
    random_num_cylinders: int = 4
    """The randomized environment draws 0..random_num_cylinders cylinders."""
    side_margin_m: float = 1.5
    """Least room between the interior wall and the enclosure in the randomized environment."""
    clearance_m: float = 0.4
    """Least free space between the vehicle footprint at start or goal and any obstacle."""
    min_start_goal_distance_m: float = 2.0
    """Least distance between start and goal."""
    placement_tries: int = 16
    """Candidate positions drawn per start, goal or cylinder before a slot is left empty."""

    def __post_init__(self):
        validate_arena(self, "env.arena.")


@dataclass(frozen=True)
class LidarConfig:
    """The 2-D scanning LiDAR (Section 3.1: 270 degrees, rear 90 excluded, 5 m, 417 beams)."""

    num_beams: int = 417
    """Beams per scan, evenly spaced over the field of view, both ends included."""
    fov_deg: float = 270.0
    """Field of view centered on the body's forward axis."""
    range_m: float = 5.0
    """Maximum range; a beam that hits nothing reads this."""
    noise_std_m: float = 0.0
    """Standard deviation of Gaussian range noise (off by default)."""
    dropout_prob: float = 0.0
    """Probability that a beam drops out and reads the maximum range (off by default)."""

    def __post_init__(self):
        validate_lidar(self, "env.lidar.")

    def beam_angles(self, xp: Any = None):
        """Beam directions relative to the body's forward axis (rad), (num_beams,): beam i at
        -fov/2 + i fov / (num_beams - 1). The one formula of the JAX LiDAR (`xp=jax.numpy`),
        the C MuJoCo LiDAR and the velocity limiter (NumPy, the default)."""
        if xp is None:
            import numpy as xp
        fov = xp.deg2rad(self.fov_deg)
        if self.num_beams == 1:
            return xp.zeros((1,))
        return -fov / 2 + xp.arange(self.num_beams) * (fov / (self.num_beams - 1))


@dataclass(frozen=True)
class ControlConfig:
    """Cascaded PX4-like controller: velocity 50 Hz -> attitude 250 Hz -> body rate 1 kHz.

    Gains start from PX4's multicopter defaults (docs/sources.md) and are tuned for the Iris-like
    vehicle in assets/quadrotor.xml (see tests/test_control.py for the responses they give).
    """

    flight_height_m: float = 1.0
    """Altitude held by the vertical loop; the LiDAR scans at this height."""
    velocity_rate_hz: float = 50.0
    """Rate of the velocity loop (paper Section 2.1)."""
    attitude_rate_hz: float = 250.0
    """Rate of the attitude loop (paper Section 2.1)."""
    rate_rate_hz: float = 1000.0
    """Rate of the body-rate loop (paper Section 2.1); equal to the physics rate."""
    vel_p_xy: float = 4.0
    """Horizontal velocity P gain, m/s^2 per m/s (PX4 MPC_XY_VEL_P_ACC 1.8, raised so a 1 m/s
    step settles within 5 % in about 0.5 s)."""
    vel_i_xy: float = 0.2
    """Horizontal velocity I gain, m/s^2 per m (PX4 0.4). The vehicle has no drag, so the
    integrator only charges during transients and then bleeds off with time constant P / I;
    0.2 keeps that tail under 2 % of the command."""
    vel_d_xy: float = 0.3
    """Horizontal velocity D gain on the measured acceleration, m/s^2 per m/s^2 (PX4 0.2,
    raised to damp the higher P: overshoot about 2 %)."""
    vel_i_limit_mps2: float = 2.0
    """Anti-windup clamp of each horizontal integrator's output, m/s^2."""
    pos_p_z: float = 1.0
    """Altitude P gain, m/s per m (PX4 MPC_Z_P 1.0)."""
    vel_p_z: float = 4.0
    """Vertical velocity P gain, m/s^2 per m/s (PX4 MPC_Z_VEL_P_ACC 4.0)."""
    vel_i_z: float = 2.0
    """Vertical velocity I gain, m/s^2 per m (PX4 MPC_Z_VEL_I_ACC 2.0)."""
    vel_i_limit_z_mps2: float = 3.0
    """Anti-windup clamp of the vertical integrator's output, m/s^2."""
    max_vz_mps: float = 1.0
    """Limit of the vertical velocity setpoint."""
    max_tilt_deg: float = 45.0
    """Tilt limit of the thrust vector (PX4 MPC_TILTMAX_AIR 45)."""
    att_p: tuple[float, float, float] = (6.5, 6.5, 2.8)
    """Attitude P gains roll, pitch, yaw, rad/s per rad (PX4 MC_ROLL_P 6.5 in current releases)."""
    rate_p: tuple[float, float, float] = (0.2, 0.2, 0.26)
    """Body-rate P gains, normalized torque per rad/s: PX4's 0.15 and yaw 0.2 times 1.3. In PX4's
    Iris SITL a unit of motor output is 1000 rad/s of rotor speed, i.e. 2 k_f w 1000 = 9.3 N
    per unit at hover, 1.3 times the linear 7.07 N per unit (f_max) of this model's rotors; so
    the same normalized gains here give the torque per rad/s that PX4's defaults give there."""
    rate_i: tuple[float, float, float] = (0.26, 0.26, 0.13)
    """Body-rate I gains, normalized torque per rad: PX4's 0.2 and yaw 0.1 times 1.3 (rate_p)."""
    rate_d: tuple[float, float, float] = (0.004, 0.004, 0.0)
    """Body-rate D gains on the measured rate, normalized torque per rad/s^2: PX4's 0.003 times
    1.3 (rate_p)."""
    rate_i_limit: float = 0.3
    """Anti-windup clamp of each rate integrator, normalized torque (PX4 MC_RR_INT_LIM 0.3)."""
    max_rate_dps: tuple[float, float, float] = (220.0, 220.0, 200.0)
    """Body-rate setpoint limits, deg/s (PX4 MC_ROLLRATE_MAX 220, yaw 200)."""

    def __post_init__(self):
        validate_control(self, None, "env.control.")


@dataclass(frozen=True)
class RewardConfig:
    """Weights of the five reward terms of Equation 2 (Table 2), and of the optional R_clear.

    k_v and k_a are printed positive in Table 2, but the text calls both penalties; they are
    stored negative here and each term is `weight * magnitude`.
    """

    k_dis: float = 2.5
    """Per metre of progress toward the goal (Eq. 3)."""
    k_v: float = -0.1
    """Per m/s of horizontal speed above speed_max (Eq. 4)."""
    k_a: float = -0.01
    """Per m/s of |dvx| + |dvy| between consecutive steps (Eq. 5)."""
    k_goal: float = 10.0
    """On first entering the goal radius (Eq. 6)."""
    k_leave: float = -3.0
    """On leaving the goal radius after having reached it (Eq. 6)."""
    k_obs: float = -5.0
    """On collision (Eq. 7)."""
    k_step: float = -3.0
    """On reaching the episode's last step without ever reaching the goal (Eq. 7)."""
    speed_max_mps: float = 3.0
    """Speed above which R_v applies (Section 3.5: 3 m/s)."""
    k_clear: float = 0.0
    """Per control step near an obstacle: k_clear at contact, falling linearly to 0 where the
    footprint's clearance reaches clear_margin_m (`mjxnav.rewards.clearance_reward`). Not in the
    paper's Eq. 2 (0, the default, is the paper's reward); a dense cost of flying close to walls
    and cylinders, where R_ng only charges the collision itself."""
    clear_margin_m: float = 0.3
    """Clearance (m, between the vehicle's footprint and the nearest obstacle) beyond which
    the k_clear term is 0."""
    clear_lookahead_s: float = 0.0
    """R_clear reads the smaller of the footprint's clearance now and at the point the vehicle
    would reach in this many seconds at its present horizontal velocity (a time-to-collision
    view: at 2.5 m/s, 0.3 s looks 0.75 m ahead), so flying fast at an obstacle costs before
    the obstacle is within clear_margin_m. 0 (the default) reads the clearance now only."""
    distance_mode: Literal["approach", "signed", "path"] = "approach"
    """R_dis as printed ("approach": progress pays, retreat is free), "signed" (retreat costs
    as much as progress pays: potential-based shaping, no reward for leaving and re-entering
    the goal; see mjxnav.rewards), or "path": "signed" on the length of the shortest path to
    the goal through the gap (`mjxnav.arena.path_distance`) instead of the straight line.
    "path" reads the layout, as a simulator's reward may; the policy never sees it."""
    path_margin_m: float = 0.35
    """With distance_mode="path": the gap is shrunk by this on each side (the vehicle's 0.25 m
    radius plus 0.1 m), so the path keeps clear of the gap's ends."""

    def __post_init__(self):
        validate_reward(self, "env.reward.")


@dataclass(frozen=True)
class RandomizationConfig:
    """Per-episode perturbations for sim-to-real robustness (`mjxnav.randomize`); all off by default.

    Each range is a pair (low, high) from which every episode draws one value uniformly (the
    latencies: a whole number of control steps). Ranges marked "magnitude" draw the size and
    then a random sign (angles) or a random horizontal direction (wind, start velocity); the
    others are signed relative changes of the modelled value (`mass=(-0.2, 0.2)`: 0.8 to 1.2
    times the MJCF's mass). A pair (v, v) fixes the value (evaluation under a fixed
    perturbation). With every range (0, 0) and `lidar_ground_hits` off the environment runs
    exactly its nominal program. `RANDOMIZATION_LIMITS` gives each range's allowed interval.
    """

    lidar_noise: tuple[float, float] = (0.0, 0.0)
    """Standard deviation of Gaussian range noise, m (returns at maximum range stay there)."""
    lidar_noise_frac: tuple[float, float] = (0.0, 0.0)
    """Standard deviation of range noise proportional to the range, as a fraction of it."""
    lidar_dropout: tuple[float, float] = (0.0, 0.0)
    """Probability that a beam drops out of a scan and reads the maximum range."""
    lidar_offset_deg: tuple[float, float] = (0.0, 0.0)
    """Magnitude of a constant angular offset of the whole scan (a mis-mounted sensor), deg."""
    lidar_ground_hits: bool = False
    """Beams of a tilted vehicle that point down hit the floor (range h / sin(depression));
    ranges to the vertical walls grow as the beam leaves the horizontal plane."""
    obs_latency: tuple[int, int] = (0, 0)
    """Control steps by which the sensed observation (goal offset, velocity, ranges) lags."""
    action_latency: tuple[int, int] = (0, 0)
    """Control steps between the policy's action and the controller receiving it (zero
    commands, i.e. hover, fill the pipeline at the start of an episode)."""
    mass: tuple[float, float] = (0.0, 0.0)
    """Relative change of the vehicle's mass; the controller keeps the modelled mass."""
    thrust: tuple[float, float] = (0.0, 0.0)
    """Relative change of the rotors' thrust coefficient (thrust and drag moment per unit of
    motor command; the controller keeps the modelled one)."""
    motor_tau: tuple[float, float] = (0.0, 0.0)
    """Relative change of the motors' time constant."""
    wind: tuple[float, float] = (0.0, 0.0)
    """Magnitude of a constant horizontal wind, m/s, in a random direction."""
    gust: tuple[float, float] = (0.0, 0.0)
    """Standard deviation of the random gust component, m/s per horizontal axis: a first-order
    Gauss-Markov process with `gust_time_constant_s` added to the constant wind."""
    gust_time_constant_s: float = 1.0
    """Correlation time of the gust process."""
    wind_drag_per_s: float = 0.3
    """Mass-normalized linear rotor drag, (m/s^2) per m/s of air speed: the wind pushes the
    vehicle with mass * this * wind (docs/sources.md: linear rotor drag)."""
    yaw_offset_deg: tuple[float, float] = (0.0, 0.0)
    """Magnitude of the offset of the start heading from the layout's, deg (the heading then
    held; the LiDAR turns with it, the goal offset stays in the world frame unless
    `EnvConfig.obs_frame` is "heading")."""
    start_speed: tuple[float, float] = (0.0, 0.0)
    """Magnitude of a horizontal start velocity, m/s, in a random direction."""
    pos_noise: tuple[float, float] = (0.0, 0.0)
    """Standard deviation of white noise on the horizontal position estimate, m."""
    vel_noise: tuple[float, float] = (0.0, 0.0)
    """Standard deviation of white noise on the horizontal velocity estimate, m/s."""
    pos_bias: tuple[float, float] = (0.0, 0.0)
    """Standard deviation of a slow bias on the horizontal position estimate, m (first-order
    Gauss-Markov with `bias_time_constant_s`, started from its stationary spread)."""
    vel_bias: tuple[float, float] = (0.0, 0.0)
    """Standard deviation of a slow bias on the horizontal velocity estimate, m/s."""
    bias_time_constant_s: float = 10.0
    """Correlation time of the estimate biases."""

    def __post_init__(self):
        validate_randomization(self, "env.randomization.")

    @property
    def enabled(self) -> bool:
        """Whether any perturbation is on (else the environment runs its nominal program)."""
        return self.lidar_ground_hits or any(
            getattr(self, name) != (0, 0) for name in RANDOMIZATION_LIMITS)


RANDOMIZATION_LIMITS = {
    "lidar_noise": (0.0, 1.0),
    "lidar_noise_frac": (0.0, 0.5),
    "lidar_dropout": (0.0, 0.99),
    "lidar_offset_deg": (0.0, 45.0),
    "obs_latency": (0, 3),
    "action_latency": (0, 3),
    "mass": (-0.5, 0.5),
    "thrust": (-0.5, 0.5),
    "motor_tau": (-0.9, 2.0),
    "wind": (0.0, 5.0),
    "gust": (0.0, 5.0),
    "yaw_offset_deg": (0.0, 180.0),
    "start_speed": (0.0, 3.0),
    "pos_noise": (0.0, 1.0),
    "vel_noise": (0.0, 1.0),
    "pos_bias": (0.0, 2.0),
    "vel_bias": (0.0, 1.0),
}
"""Each range field of `RandomizationConfig` -> the interval its pair must lie in."""


@dataclass(frozen=True)
class CollisionPreventionConfig:
    """A LiDAR velocity limiter between the policy (or planner) and the cascaded controller,
    after PX4's Collision Prevention (docs.px4.io, "Collision Prevention": set by the
    minimum distance CP_DIST, negative to disable; the vehicle slows as it nears an obstacle,
    stops at CP_DIST from it, and may still move along or away from it). Not in the paper; off
    by default. `mjxnav.safety.limit_command` is the algorithm: every beam that sees an
    obstacle at range r bounds the world-frame velocity command's component toward it by
    min(gain_per_s * d, sqrt(2 * accel_mps2 * d)), d = r - dist_m - delay_s * (the present
    speed toward it), 0 where d <= 0; most of the component along the obstacle stays (the
    command slides along a wall). Directions the LiDAR does not see (the rear 90 degrees) are
    not limited, as PX4 with CP_GO_NO_DATA = 1."""

    dist_m: float = -1.0
    """Least distance (m) between the LiDAR's centre and an obstacle that the command may close
    to (PX4's CP_DIST, measured as PX4 measures it, from the sensor: add the vehicle's own
    0.25 m radius and a margin); negative: off."""
    accel_mps2: float = 4.0
    """Braking deceleration (m/s^2) the limit allows for: the sqrt(2 a d) term, the speed
    from which the vehicle stops within the distance left."""
    gain_per_s: float = 3.0
    """Proportional limit (1/s) near the obstacle, where sqrt(2 a d) is steep: the speed that
    closes the distance left in 1 / gain_per_s seconds."""
    delay_s: float = 0.4
    """Sensor and velocity-tracking delay (s, PX4's CP_DELAY): the distance left to each
    obstacle is first shortened by what the vehicle covers toward it in this time at its
    present speed, since the cascaded controller follows a lower command only with a lag."""
    iterations: int = 3
    """Projections of the command onto the boundary of the most violated beam's limit before
    the final scaling; each removes the command's excess speed toward that beam's obstacle and
    keeps the rest (0: the scaling alone, which stops the vehicle instead of letting it slide)."""

    @property
    def enabled(self) -> bool:
        return self.dist_m >= 0


@dataclass(frozen=True)
class EnvConfig:
    """The navigation task: arena, sensor, controller, reward and episode."""

    scenario: str = "random"
    """A scenario name of `mjxnav.scenarios` (built in: 6x6, 9x9, 12x12, open, random,
    env1..env4) or a weighted mix such as "6x6:1,random:3"; every reset draws from it."""
    backend: Backend = "mjx"
    """Physics backend: "mjx" (mujoco.mjx, the reference) or "rigid" (hand-written, faster)."""
    episode_steps: int = 800
    """Control steps per episode before truncation (Table 1: 800)."""
    control_period_s: float = 0.02
    """Policy period (Table 1: 0.02 s, 50 Hz)."""
    physics_dt_s: float = 0.001
    """Physics timestep (1 ms); must match the MJCF's option timestep."""
    max_speed_cmd_mps: float = 3.0
    """Action scale: each action component in [-1, 1] maps to a velocity command of up to this
    (per axis: a diagonal command reaches sqrt(2) times it)."""
    goal_radius_m: float = 1.0
    """Radius of the goal region (Section 3.5: 1 m)."""
    goal_scale_m: float = 15.0
    """Observation scale of dx, dy to the goal (clipped to [-1, 1] beyond it)."""
    velocity_scale_mps: float = 5.0
    """Observation scale of vx, vy (clipped to [-1, 1] beyond it)."""
    obs_frame: ObsFrame = "world"
    """Frame of the policy's horizontal vectors (`mjxnav.observation`): "world" (the paper's
    as printed) gives the goal offset, the velocity and the action (velocity command) in the
    world frame; "heading" gives all three in the vehicle's heading frame (the LiDAR's):
    observed goal offset and velocity turned by minus the estimated yaw, the action turned by
    plus the yaw into the world-frame command. Then the scan and the rest of the observation
    agree whatever the heading: a vehicle off its heading by an angle flies as one on it in
    the arena turned by minus that angle about it (equivariance). Not in the paper."""
    scan_memory_frames: int = 0
    """Earlier LiDAR scans the observation also holds (its `scan_memory` field,
    `mjxnav.observation.ScanMemory`), each pooled to the nearest range of every sector of
    scan_memory_beams beams. 0 (the default, the paper's observation) holds the present scan
    only. Not in the paper: the LiDAR does not see its rear 90 degrees, and a memory keeps an
    obstacle passed at the side in the observation after it has left the scan."""
    scan_memory_period_steps: int = 5
    """Control steps between the remembered scans (the newest is this old): 5 steps is 0.1 s."""
    scan_memory_beams: int = 9
    """Beams per sector of a remembered scan (9 of the 417 give 47 sectors, 5.8 degrees each,
    as `PPOConfig.pool_beams` does for the present scan)."""
    exact_final_obs: bool = False
    """Rescan the LiDAR for info["final_obs"] on the step an episode ends, instead of reusing
    the previous step's scan (a second scan per step, for exact truncation bootstraps)."""
    min_altitude_m: float = 0.2
    """Below this the vehicle has hit the floor: a collision."""
    max_altitude_m: float = 3.0
    """Above this the vehicle has left the arena: a collision."""
    arena: ArenaConfig = field(default_factory=ArenaConfig)
    """Capacity of the compiled model and the procedural arenas' geometry."""
    lidar: LidarConfig = field(default_factory=LidarConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    randomization: RandomizationConfig = field(default_factory=RandomizationConfig)
    """Per-episode perturbations (sensor, timing, vehicle, wind, state estimate); off by default."""
    collision_prevention: CollisionPreventionConfig = field(
        default_factory=CollisionPreventionConfig)
    """The LiDAR velocity limiter of the flight stack (PX4's Collision Prevention); off by
    default (`dist_m` < 0)."""

    def __post_init__(self):
        validate_env(self)

    @property
    def substeps(self) -> int:
        """Physics substeps per control period."""
        return int(round(self.control_period_s / self.physics_dt_s))

    @property
    def observation_size(self) -> int:
        """dx, dy, vx, vy, the LiDAR ranges (and the scan memory, when on) and the previous
        action: the size of `mjxnav.observation.layout(self)`, where each field lies."""
        from mjxnav.observation import layout

        return layout(self).size

    @property
    def privileged_size(self) -> int:
        """Length of `info["privileged"]` (`mjxnav.env.PRIVILEGED_FEATURES`)."""
        return 7


@dataclass(frozen=True)
class PPOConfig:
    """PPO with GAE, separate actor and critic MLPs (Section 3.4, Table 1)."""

    num_envs: int = 256
    """Environments stepped in parallel."""
    unroll_length: int = 32
    """Steps per environment per iteration; a batch is num_envs * unroll_length steps."""
    num_minibatches: int = 4
    """Minibatches per epoch (1 = full-batch updates, as in the paper's code)."""
    num_epochs: int = 4
    """Passes over each batch (Table 1: 20 parameter updates per iteration)."""
    learning_rate: float = 3e-4
    """Adam learning rate (Table 1: 3e-3); the initial one with a linear schedule."""
    lr_schedule: Literal["constant", "linear"] = "constant"
    """Learning rate over the run: "constant", or "linear" decay to 0 at total_timesteps."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip; 0 turns it off."""
    gamma: float = 0.99
    """Discount (Table 1: 0.99)."""
    gae_lambda: float = 0.95
    """GAE lambda; 1.0 gives Monte-Carlo returns as in the paper's code."""
    clip_epsilon: float = 0.2
    """Clip range of the surrogate objective (Table 1: 0.2)."""
    value_coef: float = 0.5
    """Weight of the value loss."""
    entropy_coef: float = 0.0
    """Weight of the entropy bonus (0 in the paper's code; it has no effect with a fixed std)."""
    normalize_advantages: bool = True
    """Normalize advantages per minibatch."""
    hidden_sizes: tuple[int, ...] = (64, 64)
    """Hidden widths of the actor and of the critic (not given by the paper; docs/sources.md)."""
    lidar_encoder: Literal["mlp", "conv", "minpool", "convpool"] = "mlp"
    """How the actor and the critic read the LiDAR ranges: "mlp" (the paper's) feeds the whole
    observation to the MLP; "conv" first passes the ranges through a 1-D conv stack
    (conv_channels, conv_kernels, conv_strides; `mjxnav.networks`), whose features are the
    same filters at every bearing, and feeds those with the rest of the input; "minpool" feeds
    the nearest range of each sector of pool_beams adjacent beams instead of the ranges (no
    weights); "convpool" feeds both, the sector minima then the conv features. Not in the
    paper."""
    conv_channels: tuple[int, ...] = (16, 32)
    """Output channels of each conv layer of lidar_encoder="conv" or "convpool"."""
    conv_kernels: tuple[int, ...] = (8, 4)
    """Kernel widths (beams) of each conv layer of lidar_encoder="conv" or "convpool" (VALID
    padding: the 270-degree fan is not circular)."""
    conv_strides: tuple[int, ...] = (4, 2)
    """Strides (beams) of each conv layer of lidar_encoder="conv" or "convpool"."""
    pool_beams: int = 9
    """Beams per sector of lidar_encoder="minpool" or "convpool": the scan's ranges in order,
    cut into sectors of pool_beams beams (the last holds the remainder), each read as its
    minimum. 9 of the paper's 417 beams span 5.8 degrees: 47 sectors."""
    action_std: Literal["fixed", "learned"] = "fixed"
    """"fixed": covariance action_variance * I (Eq. 1); "learned": a state-independent log-std."""
    privileged_critic: bool = False
    """Give the critic, besides the observation, `mjxnav.env.PRIVILEGED_FEATURES` read from the
    layout (shortest-path distance to the goal, where the gap is, the clearance, the time left):
    an asymmetric actor-critic. The actor, and so the deployed policy, sees the observation only."""
    action_variance: float = 0.6
    """Variance of each action component (Eq. 1: 0.6 I, so std ~0.775); initial value if learned."""
    total_timesteps: int = 2_000_000
    """Environment steps to train for (Table 1: 2e8)."""

    def __post_init__(self):
        validate_ppo(self)


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run needs; saved whole in every run directory."""

    env: EnvConfig = field(default_factory=EnvConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    seed: int = 0
    """Seed of every random draw of the run."""
    run_dir: str = ""
    """Where logs, checkpoints and the final policy go; empty picks runs/<preset>-<time>."""
    iterations_per_chunk: int = 10
    """PPO iterations compiled into one device call; logs and checkpoints happen between chunks."""
    checkpoint_every_chunks: int = 5
    """Write a checkpoint every this many chunks (and always at the end)."""
    eval_every_chunks: int = 0
    """Evaluate on held-out layouts every this many chunks; 0 only evaluates at the end."""
    eval_scenario: str = "6x6"
    """Scenario (a name of `mjxnav.scenarios`) of the periodic and final evaluation."""
    eval_trials: int = 100
    """Trials of each evaluation."""
    eval_seed: int = 12345
    """Seed of the held-out evaluation layouts (disjoint from training draws)."""
    progress: bool = True
    """Show a live progress line."""
    num_devices: int = 0
    """Devices to split the environments over (data parallel); 0 uses every device JAX sees."""
    distributed: bool = False
    """Call jax.distributed.initialize() first, for multi-host runs (coordinator from the
    cluster environment, e.g. SLURM or JAX_COORDINATOR_ADDRESS)."""
    divergence_limit: float = 1e6
    """Stop the run (status 3, keeping the last good checkpoint) when an iteration's |loss|,
    |value loss| or gradient norm exceeds this: divergence with finite numbers, as a NaN."""

    def __post_init__(self):
        validate(self)


def conv_output_length(num_beams: int, kernels: tuple[int, ...], strides: tuple[int, ...]) -> int:
    """Output positions left by a VALID-padded 1-D conv stack on `num_beams` inputs (0 when a
    kernel is wider than what reaches it)."""
    length = num_beams
    for kernel, stride in zip(kernels, strides):
        length = (length - kernel) // stride + 1 if length >= kernel else 0
    return length


def pool_sectors(num_beams: int, pool_beams: int) -> int:
    """Sectors of lidar_encoder="minpool" or "convpool" on `num_beams` ranges:
    ceil(num_beams / pool_beams)."""
    return -(-num_beams // pool_beams)


def check_lidar_encoder(ppo: PPOConfig, num_beams: int, prefix: str = "ppo.") -> None:
    """Raise ConfigError unless a conv encoder (lidar_encoder="conv" or "convpool") leaves at
    least one output position on `num_beams` ranges, and a min-pool one ("minpool" or
    "convpool") has sectors no wider than the scan; the "mlp" encoder fits any scan."""
    if ppo.lidar_encoder in ("minpool", "convpool"):
        _check(ppo.pool_beams <= num_beams, f"{prefix}pool_beams",
               f"in [1, {num_beams}] (the LiDAR's beams)", ppo.pool_beams)
    if ppo.lidar_encoder not in ("conv", "convpool"):
        return
    length = conv_output_length(num_beams, ppo.conv_kernels, ppo.conv_strides)
    _check(length >= 1, f"{prefix}conv_kernels", f"a stack (with conv_strides={ppo.conv_strides}) "
           f"that leaves >= 1 output position on the {num_beams} LiDAR beams", ppo.conv_kernels)


def critic_input_size(env: EnvConfig, ppo: PPOConfig) -> int:
    """What the critic reads: the observation, plus the privileged features if enabled."""
    return env.observation_size + (env.privileged_size if ppo.privileged_critic else 0)


# -------------------------------------------------------------------------------- validation


def _check(ok: bool, name: str, allowed: str, value) -> None:
    if not ok:
        raise ConfigError(f"{name} must be {allowed} (got {value!r})")


MAX_INT = 2**31 - 1
"""Largest integer a config field may hold: JAX runs in int32."""


def _finite_fields(obj, prefix: str) -> None:
    """Every float field (or tuple of floats) finite, every int field within int32, recursing into
    nested configs: NaN or inf is never a meaningful setting."""
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            _finite_fields(v, f"{prefix}{f.name}.")
            continue
        for x in (v if isinstance(v, tuple) else (v,)):
            if isinstance(x, bool):
                continue
            if isinstance(x, float):
                _check(math.isfinite(x), f"{prefix}{f.name}", "a finite number", v)
            elif isinstance(x, int):
                _check(-MAX_INT <= x <= MAX_INT, f"{prefix}{f.name}", f"at most {MAX_INT} in size", v)


def _positive(obj, prefix: str, *names: str) -> None:
    for n in names:
        v = getattr(obj, n)
        _check(v > 0 and math.isfinite(v), f"{prefix}{n}", "> 0", v)


def _range_pair(value, name: str, low: float = 0.0) -> None:
    ok = len(value) == 2 and low < value[0] <= value[1] and all(map(math.isfinite, value))
    _check(ok, name, f"a pair low <= high with low > {low}", value)


def parse_arena_mix(spec: str) -> tuple[tuple[str, ...], tuple[float, ...]]:
    """Parse "6x6" or "6x6:1,random:3" into scenario names and normalized weights."""
    names, weights = [], []
    for part in spec.split(","):
        name, _, w = part.strip().partition(":")
        if not scenarios.is_registered(name):
            raise ConfigError(
                f"env.scenario must name scenarios from {', '.join(scenarios.names())}, optionally "
                f"weighted as name:weight (got {spec!r})"
            )
        try:
            weight = float(w) if w else 1.0
        except ValueError:
            weight = -1.0
        _check(weight > 0 and math.isfinite(weight), "env.scenario weight", "> 0", w)
        names.append(name)
        weights.append(weight)
    total = sum(weights)
    return tuple(names), tuple(w / total for w in weights)


def validate_arena(cfg: ArenaConfig, prefix: str = "arena.") -> None:
    """Raise ValueError naming the first out-of-range field of an ArenaConfig."""
    _finite_fields(cfg, prefix)
    _check(cfg.max_walls >= 6, f"{prefix}max_walls", ">= 6 (enclosure and interior wall)", cfg.max_walls)
    _check(cfg.max_cylinders >= 2, f"{prefix}max_cylinders", ">= 2 (Table 3 env1)", cfg.max_cylinders)
    _positive(cfg, prefix, "wall_thickness_m", "wall_height_m", "cylinder_radius_m",
              "vehicle_radius_m", "open_span_m", "open_bounds_m", "side_margin_m",
              "min_start_goal_distance_m")
    _check(cfg.clearance_m >= 0, f"{prefix}clearance_m", ">= 0", cfg.clearance_m)
    _check(0 <= cfg.random_num_cylinders <= cfg.max_cylinders, f"{prefix}random_num_cylinders",
           f"in [0, max_cylinders={cfg.max_cylinders}]", cfg.random_num_cylinders)
    _check(cfg.placement_tries >= 1, f"{prefix}placement_tries", ">= 1", cfg.placement_tries)
    _range_pair(cfg.random_size_range_m, f"{prefix}random_size_range_m")
    _range_pair(cfg.random_gap_width_range_m, f"{prefix}random_gap_width_range_m")
    _range_pair(cfg.gap_y_m, f"{prefix}gap_y_m", low=-math.inf)
    min_gap = 2 * cfg.vehicle_radius_m
    _check(cfg.random_gap_width_range_m[0] > min_gap, f"{prefix}random_gap_width_range_m",
           f"wider than the vehicle (low > {min_gap:g} m)", cfg.random_gap_width_range_m)
    _check(cfg.gap_y_m[1] - cfg.gap_y_m[0] > min_gap, f"{prefix}gap_y_m",
           f"an opening wider than the vehicle (> {min_gap:g} m)", cfg.gap_y_m)
    room = 2 * cfg.side_margin_m + cfg.wall_thickness_m
    _check(cfg.random_size_range_m[0] > room, f"{prefix}random_size_range_m",
           f"able to hold the interior wall and two sides (low > {room:g} m)", cfg.random_size_range_m)
    _check(cfg.open_bounds_m > cfg.open_span_m, f"{prefix}open_bounds_m",
           f"> open_span_m={cfg.open_span_m}", cfg.open_bounds_m)


def validate_collision_prevention(cfg: CollisionPreventionConfig, range_m: float,
                                  prefix: str = "collision_prevention.") -> None:
    """Raise ValueError naming the first out-of-range field of a CollisionPreventionConfig."""
    _finite_fields(cfg, prefix)
    _check(cfg.dist_m < range_m, f"{prefix}dist_m",
           f"< 0 (off) or in [0, {range_m:g}) (the LiDAR's range)", cfg.dist_m)
    _check(0 <= cfg.delay_s <= 2, f"{prefix}delay_s", "in [0, 2] s", cfg.delay_s)
    _positive(cfg, prefix, "accel_mps2", "gain_per_s")
    whole = isinstance(cfg.iterations, int) and not isinstance(cfg.iterations, bool)
    _check(whole and 0 <= cfg.iterations <= 16, f"{prefix}iterations", "a whole number in [0, 16]",
           cfg.iterations)


def validate_lidar(cfg: LidarConfig, prefix: str = "lidar.") -> None:
    """Raise ValueError naming the first out-of-range field of a LidarConfig."""
    _finite_fields(cfg, prefix)
    _check(cfg.num_beams >= 1, f"{prefix}num_beams", ">= 1", cfg.num_beams)
    _check(0 < cfg.fov_deg <= 360, f"{prefix}fov_deg", "in (0, 360]", cfg.fov_deg)
    _positive(cfg, prefix, "range_m")
    _check(cfg.noise_std_m >= 0, f"{prefix}noise_std_m", ">= 0", cfg.noise_std_m)
    _check(0 <= cfg.dropout_prob < 1, f"{prefix}dropout_prob", "in [0, 1)", cfg.dropout_prob)


def check_randomization_range(name: str, value, prefix: str = "randomization.") -> None:
    """Raise ValueError unless `value` is an allowed (low, high) range of field `name` of
    RandomizationConfig (`RANDOMIZATION_LIMITS`)."""
    low, high = RANDOMIZATION_LIMITS[name]
    integral = isinstance(low, int)
    ok = (isinstance(value, tuple) and len(value) == 2
          and all(isinstance(x, int) if integral else isinstance(x, (int, float)) for x in value)
          and not any(isinstance(x, bool) for x in value)
          and all(map(math.isfinite, value)) and low <= value[0] <= value[1] <= high)
    kind = "whole numbers" if integral else "numbers"
    _check(ok, f"{prefix}{name}", f"a pair of {kind} low <= high within [{low:g}, {high:g}]", value)


def validate_randomization(cfg: RandomizationConfig, prefix: str = "randomization.") -> None:
    """Raise ValueError naming the first out-of-range field of a RandomizationConfig."""
    for name in RANDOMIZATION_LIMITS:
        check_randomization_range(name, getattr(cfg, name), prefix)
    _check(isinstance(cfg.lidar_ground_hits, bool), f"{prefix}lidar_ground_hits", "true or false",
           cfg.lidar_ground_hits)
    _positive(cfg, prefix, "gust_time_constant_s", "bias_time_constant_s")
    _check(cfg.wind_drag_per_s >= 0 and math.isfinite(cfg.wind_drag_per_s),
           f"{prefix}wind_drag_per_s", ">= 0", cfg.wind_drag_per_s)


def validate_control(cfg: ControlConfig, physics_dt_s: float | None = 0.001,
                     prefix: str = "control.") -> None:
    """Raise ValueError naming the first out-of-range field of a ControlConfig; the loop rates
    must divide the physics rate 1 / physics_dt_s (None: not checked, the config alone does not
    know its physics step)."""
    _finite_fields(cfg, prefix)
    _positive(cfg, prefix, "flight_height_m", "velocity_rate_hz", "attitude_rate_hz", "rate_rate_hz",
              "max_vz_mps")
    _check(0 < cfg.max_tilt_deg < 90, f"{prefix}max_tilt_deg", "in (0, 90)", cfg.max_tilt_deg)
    physics_hz = 1.0 / physics_dt_s if physics_dt_s is not None else math.inf
    for name in () if physics_dt_s is None else ("velocity_rate_hz", "attitude_rate_hz", "rate_rate_hz"):
        hz = getattr(cfg, name)
        ratio = physics_hz / hz
        _check(hz <= physics_hz and abs(ratio - round(ratio)) < 1e-6, f"{prefix}{name}",
               f"a divisor of the physics rate {physics_hz:g} Hz", hz)
    for name in ("vel_p_xy", "vel_i_xy", "vel_d_xy", "vel_i_limit_mps2", "pos_p_z", "vel_p_z",
                 "vel_i_z", "vel_i_limit_z_mps2", "rate_i_limit"):
        v = getattr(cfg, name)
        _check(v >= 0 and math.isfinite(v), f"{prefix}{name}", ">= 0", v)
    for name in ("att_p", "rate_p", "rate_i", "rate_d", "max_rate_dps"):
        v = getattr(cfg, name)
        _check(len(v) == 3 and all(x >= 0 and math.isfinite(x) for x in v), f"{prefix}{name}",
               "three values >= 0 (roll, pitch, yaw)", v)


def validate_env(cfg: EnvConfig, prefix: str = "env.") -> None:
    """Raise ValueError naming the first out-of-range field of an EnvConfig."""
    _finite_fields(cfg, prefix)
    parse_arena_mix(cfg.scenario)
    _literal_fields(cfg, prefix)
    _check(cfg.episode_steps >= 1, f"{prefix}episode_steps", ">= 1", cfg.episode_steps)
    _positive(cfg, prefix, "control_period_s", "physics_dt_s", "max_speed_cmd_mps", "goal_radius_m",
              "goal_scale_m", "velocity_scale_mps", "max_altitude_m")
    ratio = cfg.control_period_s / cfg.physics_dt_s
    _check(abs(ratio - round(ratio)) < 1e-6 and round(ratio) >= 1, f"{prefix}control_period_s",
           f"a whole multiple of physics_dt_s={cfg.physics_dt_s}", cfg.control_period_s)
    _check(0 <= cfg.min_altitude_m < cfg.control.flight_height_m < cfg.max_altitude_m,
           f"{prefix}control.flight_height_m", "between min_altitude_m and max_altitude_m",
           cfg.control.flight_height_m)
    beams = cfg.lidar.num_beams
    for name, low, high in (("scan_memory_frames", 0, 16), ("scan_memory_period_steps", 1, 50),
                            ("scan_memory_beams", 1, beams)):
        v = getattr(cfg, name)
        whole = isinstance(v, int) and not isinstance(v, bool)
        # The sector width matters only with a memory on (then at most the scan's beams).
        _check(whole and low <= v and (v <= high or name == "scan_memory_beams"
                                       and not cfg.scan_memory_frames),
               f"{prefix}{name}", f"a whole number in [{low}, {high}]", v)
    validate_arena(cfg.arena, prefix + "arena.")
    validate_lidar(cfg.lidar, prefix + "lidar.")
    validate_randomization(cfg.randomization, prefix + "randomization.")
    validate_collision_prevention(cfg.collision_prevention, cfg.lidar.range_m,
                                  prefix + "collision_prevention.")
    validate_control(cfg.control, cfg.physics_dt_s, prefix + "control.")
    for name in ("velocity_rate_hz", "attitude_rate_hz"):
        period = (1.0 / getattr(cfg.control, name)) / cfg.physics_dt_s
        _check(cfg.substeps % round(period) == 0, f"{prefix}control.{name}",
               f"a rate whose period divides control_period_s={cfg.control_period_s}",
               getattr(cfg.control, name))
    validate_reward(cfg.reward, prefix + "reward.")


def validate_reward(cfg: RewardConfig, prefix: str = "reward.") -> None:
    """Raise ValueError naming the first out-of-range field of a RewardConfig."""
    _finite_fields(cfg, prefix)
    _literal_fields(cfg, prefix)
    _positive(cfg, prefix, "speed_max_mps")
    _check(cfg.path_margin_m >= 0 and math.isfinite(cfg.path_margin_m),
           f"{prefix}path_margin_m", ">= 0", cfg.path_margin_m)
    _check(cfg.k_clear <= 0, f"{prefix}k_clear", "<= 0 (a penalty)", cfg.k_clear)
    _positive(cfg, prefix, "clear_margin_m")
    _check(0 <= cfg.clear_lookahead_s <= 2, f"{prefix}clear_lookahead_s", "in [0, 2] s",
           cfg.clear_lookahead_s)


def validate_ppo(cfg: PPOConfig, prefix: str = "ppo.") -> None:
    """Raise ValueError naming the first out-of-range field of a PPOConfig."""
    _finite_fields(cfg, prefix)
    for name in ("num_envs", "unroll_length", "num_minibatches", "num_epochs", "total_timesteps"):
        _check(getattr(cfg, name) >= 1, f"{prefix}{name}", ">= 1", getattr(cfg, name))
    batch = cfg.num_envs * cfg.unroll_length
    _check(batch <= MAX_INT, f"{prefix}num_envs", f"such that num_envs * unroll_length <= {MAX_INT} "
           f"(unroll_length={cfg.unroll_length})", cfg.num_envs)
    _check(batch % cfg.num_minibatches == 0, f"{prefix}num_minibatches",
           f"a divisor of num_envs * unroll_length = {batch}", cfg.num_minibatches)
    _positive(cfg, prefix, "learning_rate", "clip_epsilon", "action_variance")
    _check(0 < cfg.gamma <= 1, f"{prefix}gamma", "in (0, 1]", cfg.gamma)
    _check(0 <= cfg.gae_lambda <= 1, f"{prefix}gae_lambda", "in [0, 1]", cfg.gae_lambda)
    for name in ("max_grad_norm", "value_coef", "entropy_coef"):
        v = getattr(cfg, name)
        _check(v >= 0 and math.isfinite(v), f"{prefix}{name}", ">= 0", v)
    _check(len(cfg.hidden_sizes) >= 1 and all(h >= 1 for h in cfg.hidden_sizes),
           f"{prefix}hidden_sizes", "one or more widths >= 1", cfg.hidden_sizes)
    _check(isinstance(cfg.pool_beams, int) and not isinstance(cfg.pool_beams, bool)
           and cfg.pool_beams >= 1, f"{prefix}pool_beams", "a whole number >= 1", cfg.pool_beams)
    for name in ("conv_channels", "conv_kernels", "conv_strides"):
        v = getattr(cfg, name)
        _check(len(v) >= 1 and all(isinstance(x, int) and not isinstance(x, bool) and x >= 1
                                   for x in v), f"{prefix}{name}", "one or more whole numbers >= 1", v)
    _check(len(cfg.conv_kernels) == len(cfg.conv_channels), f"{prefix}conv_kernels",
           f"one width per layer of conv_channels ({len(cfg.conv_channels)})", cfg.conv_kernels)
    _check(len(cfg.conv_strides) == len(cfg.conv_channels), f"{prefix}conv_strides",
           f"one stride per layer of conv_channels ({len(cfg.conv_channels)})", cfg.conv_strides)
    _literal_fields(cfg, prefix)


def validate(cfg: TrainConfig) -> TrainConfig:
    """Check every field of a TrainConfig; return it unchanged or raise a one-line ValueError."""
    _finite_fields(cfg, "")
    validate_env(cfg.env)
    validate_ppo(cfg.ppo)
    check_lidar_encoder(cfg.ppo, cfg.env.lidar.num_beams)
    _check(cfg.divergence_limit > 0, "divergence_limit", "> 0", cfg.divergence_limit)
    chunk = cfg.ppo.num_envs * cfg.ppo.unroll_length * cfg.iterations_per_chunk
    _check(chunk <= MAX_INT, "ppo.num_envs", f"such that a chunk of num_envs * unroll_length * "
           f"iterations_per_chunk steps is at most {MAX_INT} (unroll_length={cfg.ppo.unroll_length}, "
           f"iterations_per_chunk={cfg.iterations_per_chunk})", cfg.ppo.num_envs)
    for name in ("iterations_per_chunk", "checkpoint_every_chunks", "eval_trials"):
        _check(getattr(cfg, name) >= 1, name, ">= 1", getattr(cfg, name))
    _check(cfg.eval_every_chunks >= 0, "eval_every_chunks", ">= 0", cfg.eval_every_chunks)
    _check(cfg.num_devices >= 0, "num_devices", ">= 0 (0: every device)", cfg.num_devices)
    _check(scenarios.is_registered(cfg.eval_scenario), "eval_scenario",
           f"one of {', '.join(scenarios.names())}", cfg.eval_scenario)
    _check(0 <= cfg.seed < 2**31, "seed", "in [0, 2**31)", cfg.seed)
    return cfg


# ----------------------------------------------------------------------------------- presets


def _paper() -> TrainConfig:
    """Table 1 as printed: 4056 steps per batch, 20 full-batch updates, lr 3e-3, MC returns."""
    return TrainConfig(
        env=EnvConfig(scenario="6x6"),
        ppo=PPOConfig(
            num_envs=8,
            unroll_length=507,  # 8 * 507 = 4056 timesteps per batch
            num_minibatches=1,
            num_epochs=20,
            learning_rate=3e-3,
            max_grad_norm=0.0,
            gamma=0.99,
            gae_lambda=1.0,
            clip_epsilon=0.2,
            value_coef=1.0,
            action_std="fixed",
            action_variance=0.6,
            total_timesteps=200_000_000,
        ),
        iterations_per_chunk=1,
        checkpoint_every_chunks=500,
    )


def _gpu() -> TrainConfig:
    """Thousands of MJX environments on one accelerator, the randomized environment, 2e8 steps.

    The recipe of `experiments/results/recipe/`, chosen on the rigid backend on a 2-core CPU
    (30 M-step screens over two seeds, then 2e8-step runs of one seed each), then at 2e8 steps
    on one GPU. With a 3 m/s command limit, on one H100 (`experiments/results/recipe/h100_2e8/`):
    92.2 % on 1000 held-out random layouts with MJX (seed 0) and 92.5 % over three rigid seeds,
    with 6 % collisions. The velocity command is limited to 2 m/s per axis (`EnvConfig.max_speed_cmd_mps`;
    the paper gives R_v's 3 m/s threshold and no bound on the action): on one H200 at 2e8 steps
    (`experiments/results/recipe/h200_2e8_speed2/`), 93.7 % over three rigid seeds (94 / 94 / 93)
    with 4.0 % collisions, and 93 % with MJX (seed 0). The recipe: 4,096 environments (four times the PPO
    iterations of the first version's 16,384) and lr 3e-3 (Table 1's; 1e-3 gave 79 % where 3e-3 gave 83 % on the same 1000
    held-out layouts at 2e8 steps, and 58 % against 67 % at 30 M), R_dis on the shortest path through the gap
    (`RewardConfig.distance_mode="path"`), a critic that also reads the layout
    (`PPOConfig.privileged_critic`), the goal offset scaled by 5 m instead of 15 m, R_clear
    at -0.3 with a 0.3 s look-ahead (`RewardConfig.clear_lookahead_s`; against -0.1 without
    it, on 1000 layouts at 30 M steps over two seeds: 87.9 % against 85.7 % with 64-64
    networks, collisions 5.8 % against 12.3 %, `cpu_30M_minpool_kclear03/`; with 256-256
    over three seeds, 92.1 % against 88.9 %, collisions 4.1 % against 9.9 %,
    `cpu_30M_minpool_w256_kclear03/` and `cpu_30M_w256_seed2/`),
    and the min-pool LiDAR encoder (`PPOConfig.lidar_encoder="minpool"`: the nearest
    range of each 9-beam sector in place of the 417 ranges; at 30 M steps 87 % against 67 % on
    the same 200 layouts over two seeds, `experiments/results/recipe/cpu_30M_minpool/`; at 2e8
    steps 87.7 % against 83.6 % on 1000 layouts, one seed against two, `cpu_2e8_minpool/`), and
    256-256 hidden layers in place of 64-64 (the paper gives no width; at 30 M steps 88.7 %
    against 85.7 % on 1000 layouts, two seeds each, `cpu_30M_minpool_w256/`). Only the reward
    and the critic read the layout; the actor reads the paper's observation, pooled.

    Half the training episodes are `random-dense` layouts: 4-8 cylinders in place of the random
    layout's 0-4 (not in the paper, whose randomized environment is the training and the test
    distribution at once). On one H100 at 2e8 steps over six rigid seeds
    (`experiments/results/recipe/h100_2e8_dense/`): 95.0 % against 94.5 % for training on
    `random` alone (+0.5 [-0.3, +1.3] points), collisions 3.2 % against 4.0 % (-0.9 [-1.5,
    -0.2]); the same policies on another 1000 layouts 95.9 % against 94.8 % (+1.2 [+0.4,
    +1.9]); with MJX, seed 0, 95.3 %. Evaluation stays on `random`.
    """
    return TrainConfig(
        env=EnvConfig(scenario="random:1,random-dense:1", backend="mjx", goal_scale_m=5.0,
                      max_speed_cmd_mps=2.0,
                      reward=RewardConfig(distance_mode="path", k_clear=-0.3,
                                          clear_lookahead_s=0.3)),
        ppo=PPOConfig(
            num_envs=4096,
            num_minibatches=8,
            learning_rate=3e-3,
            lr_schedule="linear",
            action_std="learned",
            action_variance=0.25,
            privileged_critic=True,
            lidar_encoder="minpool",
            hidden_sizes=(256, 256),
            total_timesteps=200_000_000,
        ),
        checkpoint_every_chunks=40,
        eval_every_chunks=16,
        eval_scenario="random",
        eval_trials=1000,
    )


def _cpu() -> TrainConfig:
    """The default without an accelerator: the 6x6 arena, the rigid backend, about 10 minutes.

    The 6x6 arena needs 6 walls and no cylinder, so the model holds 6 wall and 2 cylinder
    slots: the LiDAR, the main cost on a CPU, casts against 8 primitives instead of 16. The
    learning rate decays linearly to 0, which lets the policy settle by the end of the run
    (at a constant rate, 10 M steps ended anywhere between 44 % and 79 % success in our runs;
    with the decay, 96-97 %).
    """
    return TrainConfig(
        env=EnvConfig(scenario="6x6", backend="rigid", reward=RewardConfig(distance_mode="signed"),
                      arena=ArenaConfig(max_walls=6, max_cylinders=2, random_num_cylinders=2)),
        ppo=PPOConfig(
            learning_rate=1e-3,
            lr_schedule="linear",
            action_std="learned",
            action_variance=0.25,
            total_timesteps=10_000_000,
        ),
        eval_every_chunks=20,
    )


def _tiny() -> TrainConfig:
    """Seconds on a CPU: for tests and notebooks."""
    return TrainConfig(
        env=EnvConfig(scenario="6x6", backend="rigid", episode_steps=100),
        ppo=PPOConfig(
            num_envs=16,
            unroll_length=16,
            num_minibatches=1,
            num_epochs=2,
            learning_rate=1e-3,
            hidden_sizes=(32, 32),
            total_timesteps=16 * 16 * 4,
        ),
        iterations_per_chunk=2,
        checkpoint_every_chunks=1,
        eval_trials=8,
        progress=False,
    )


TRAINING_RANDOMIZATION = RandomizationConfig(
    lidar_noise=(0.0, 0.05), lidar_noise_frac=(0.0, 0.02), lidar_dropout=(0.0, 0.05),
    lidar_offset_deg=(0.0, 3.0), obs_latency=(0, 3), action_latency=(0, 3), mass=(-0.2, 0.2),
    thrust=(-0.1, 0.1), motor_tau=(-0.3, 0.3), wind=(0.0, 1.5), gust=(0.0, 0.5),
    yaw_offset_deg=(0.0, 20.0), start_speed=(0.0, 1.0), pos_noise=(0.0, 0.05),
    vel_noise=(0.0, 0.1), pos_bias=(0.0, 0.1), vel_bias=(0.0, 0.05),
)
"""The ranges the `*-dr` presets train with (issue 15): LiDAR noise up to 5 cm plus 2 %, 5 %
dropout, a 3 degree mounting offset; 0-3 steps of observation and action latency; mass +-20 %,
thrust coefficient +-10 %, motor time constant +-30 %; wind up to 1.5 m/s plus gusts of 0.5 m/s
(about 2 m/s at most); start heading up to 20 degrees off (the heading drift of aggressive
flight, README) and up to 1 m/s of start velocity; position and velocity estimates with 5 cm and
0.1 m/s of noise and 10 cm and 5 cm/s of slow bias."""


def randomized(cfg: TrainConfig, ranges: RandomizationConfig = TRAINING_RANDOMIZATION) -> TrainConfig:
    """`cfg` with `ranges` drawn per episode in training (and in its periodic evaluations)."""
    return dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, randomization=ranges))


def _gpu_dr() -> TrainConfig:
    """The `gpu` preset trained under `TRAINING_RANDOMIZATION`: its nominal counterpart for a
    nominal vs randomized comparison."""
    return randomized(_gpu())


def _cpu_dr() -> TrainConfig:
    """The `cpu` preset trained under `TRAINING_RANDOMIZATION`."""
    return randomized(_cpu())


PRESETS = {"paper": _paper, "gpu": _gpu, "cpu": _cpu, "tiny": _tiny, "gpu-dr": _gpu_dr,
           "cpu-dr": _cpu_dr}
"""Preset name -> function building a fresh TrainConfig."""


def preset(name: str) -> TrainConfig:
    """A fresh TrainConfig for a preset name (paper, gpu, cpu, tiny, gpu-dr, cpu-dr)."""
    if name not in PRESETS:
        raise ConfigError(f"preset must be one of {', '.join(PRESETS)} (got {name!r})")
    return PRESETS[name]()


def override(cfg, values) -> Any:
    """`cfg` with each dotted field of `values` replaced, e.g. {"ppo.num_envs": 256,
    "env.arena.max_walls": 6}; nested configs are rebuilt (and so checked) on the way up.
    An unknown path raises a ConfigError naming it."""
    out = cfg
    for path, value in dict(values).items():
        out = _replace_path(out, path.split("."), value, path)
    return out


def _replace_path(obj, parts: list[str], value, path: str):
    head, rest = parts[0], parts[1:]
    if not dataclasses.is_dataclass(obj) or head not in {f.name for f in dataclasses.fields(obj)}:
        raise ConfigError(f"{path} is not a config field")
    new = _replace_path(getattr(obj, head), rest, value, path) if rest else value
    return dataclasses.replace(obj, **{head: new})


def to_dict(cfg) -> dict:
    """A JSON-ready dict of any config dataclass."""
    return dataclasses.asdict(cfg)


RENAMED_KEYS = (
    (EnvConfig, "arena", str, "scenario"),
    (EnvConfig, "arena_config", dict, "arena"),
    (TrainConfig, "eval_arena", str, "eval_scenario"),
)
"""Keys of files written before a field was renamed, which `from_dict` still reads: (config
class, old key, type of the old value, field now). Applied in order, each only where the key
holds a value of that type: so an EnvConfig's "arena" holding a string is the old scenario name
(`EnvConfig.scenario`), while "arena" holding a dict is the new `ArenaConfig`, and the old
"arena_config" then moves into its place (issue 14). A file holding both an old key and its
new name is rejected."""


def _renamed_keys(cls, data: dict) -> dict:
    """`data` with the old keys of `RENAMED_KEYS` for `cls` under their current names."""
    renames = [(old, kind, new) for c, old, kind, new in RENAMED_KEYS if c is cls]
    if not renames:
        return data
    data = dict(data)
    for old, kind, new in renames:
        if old in data and isinstance(data[old], kind):
            if new in data:
                raise ConfigError(f"{cls.__name__} holds both {old!r} (the name before {new!r}) "
                                  f"and {new!r}")
            data[new] = data.pop(old)
    return data


def from_dict(cls, data: dict):
    """Rebuild a config dataclass from `to_dict` output: nested configs by their type hints,
    tuples restored; keys renamed since the file was written read as their new fields
    (`RENAMED_KEYS`); unknown keys rejected."""
    kwargs = {}
    hints = _hints(cls)
    for key, value in _renamed_keys(cls, data).items():
        if key not in hints:
            raise ConfigError(f"{cls.__name__} has no field {key!r}")
        kind = hints[key]
        if dataclasses.is_dataclass(kind) and isinstance(value, dict):
            kwargs[key] = from_dict(kind, value)
        elif isinstance(value, list):
            kwargs[key] = tuple(value)
        else:
            kwargs[key] = value
    return cls(**kwargs)


@functools.lru_cache(maxsize=None)
def _hints(cls) -> dict:
    """Field name -> resolved type of a config dataclass."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def _literal_fields(obj, prefix: str) -> None:
    """Every field typed `Literal[...]` holds one of its values (the type is the only list),
    recursing into nested configs."""
    for name, kind in _hints(type(obj)).items():
        if dataclasses.is_dataclass(kind):
            _literal_fields(getattr(obj, name), f"{prefix}{name}.")
        elif typing.get_origin(kind) is Literal:
            allowed = typing.get_args(kind)
            value = getattr(obj, name)
            _check(value in allowed, f"{prefix}{name}", "one of " + ", ".join(map(str, allowed)), value)
