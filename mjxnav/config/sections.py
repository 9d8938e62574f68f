"""The config sections: typed, frozen dataclasses, one docstring per field.

Each section checks its own fields on construction (`__post_init__`, through
`mjxnav.config.validation`); a container checks only what spans its sections."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from mjxnav.config.validation import (
    RANDOMIZATION_LIMITS,
    validate,
    validate_arena,
    validate_control,
    validate_curriculum,
    validate_env,
    validate_lidar,
    validate_ppo,
    validate_randomization,
    validate_reward,
)

Backend = Literal["mjx", "rigid"]
"""Physics backend: `mjx` steps `mujoco.mjx` (the reference); `rigid` is a hand-written free
rigid body that reproduces MJX's Euler step for this contact-free vehicle, much faster."""

ObsFrame = Literal["world", "heading"]
"""Frame of the policy's goal offset, velocity and action (`EnvConfig.obs_frame`; the same list
as `mjxnav.task.observation.FRAMES`)."""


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
    clutter_num_cylinders: tuple[int, int] = (8, 16)
    """The `clutter` level draws this many cylinders (inclusive), capped by max_cylinders (so
    8 every draw with the default 8 slots; max_cylinders >= 16 gives the whole range)."""
    clutter_cylinder_radius_range_m: tuple[float, float] = (0.2, 0.5)
    """Range of the `clutter` level's cylinder radii, drawn per cylinder."""
    clutter_num_boxes: int = 2
    """Free-standing, turned boxes of the `clutter` level, capped by the wall slots past the
    room's six (max_walls - 6: 2 by default)."""
    clutter_box_half_range_m: tuple[float, float] = (0.2, 0.6)
    """Range of each half-extent of the `clutter` level's boxes."""
    clutter_placement_tries: int = 64
    """Candidate positions per `clutter` obstacle before its slot is left empty."""
    narrow_size_range_m: tuple[float, float] = (8.0, 12.0)
    """Range of each side of the `narrow` level's enclosure, sampled independently."""
    narrow_gap_width_range_m: tuple[float, float] = (0.7, 1.0)
    """Range of the `narrow` level's two gap widths (never under 2 vehicle_radius_m +
    narrow_gap_margin_m: 0.6 m by default, so a 0.7 m gap leaves 0.1 m a side)."""
    narrow_gap_margin_m: float = 0.1
    """Least play (both sides together) a `narrow` gap leaves around the vehicle's footprint."""
    narrow_corridor_range_m: tuple[float, float] = (1.5, 2.5)
    """Range of the distance between the `narrow` level's two interior walls."""
    narrow_gap_offset_m: float = 2.0
    """Least distance between the centres of the `narrow` level's two gaps (the S-bend)."""
    dynamic_num_cylinders: tuple[int, int] = (4, 12)
    """The `dynamic` level draws this many moving cylinders (inclusive), capped by max_cylinders."""
    dynamic_cylinder_radius_range_m: tuple[float, float] = (0.2, 0.4)
    """Range of the `dynamic` level's cylinder radii, drawn per cylinder."""
    dynamic_speed_range_mps: tuple[float, float] = (0.3, 1.5)
    """Range of the `dynamic` level's cylinder speeds (kept through every bounce)."""
    dynamic_start_clear_s: float = 1.0
    """No `dynamic` cylinder can reach the start footprint (plus clearance_m) before this."""
    dynamic_placement_tries: int = 16
    """Candidate positions per `dynamic` cylinder before its slot is left empty (a fresh
    layout is drawn for every environment every step, at auto-reset: this is its cost)."""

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
        xp = np if xp is None else xp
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
        validate_control(self, "env.control.")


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
    footprint's clearance reaches clear_margin_m (`mjxnav.task.rewards.clearance_reward`). Not in the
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
    the goal; see mjxnav.task.rewards), or "path": "signed" on the length of the shortest path to
    the goal through the gap (`mjxnav.arena.path_distance`) instead of the straight line.
    "path" reads the layout, as a simulator's reward may; the policy never sees it."""
    path_margin_m: float = 0.35
    """With distance_mode="path": the gap is shrunk by this on each side (the vehicle's 0.25 m
    radius plus 0.1 m), so the path keeps clear of the gap's ends."""

    def __post_init__(self):
        validate_reward(self, "env.reward.")


@dataclass(frozen=True)
class RandomizationConfig:
    """Per-episode perturbations for sim-to-real robustness (`mjxnav.task.randomize`); all off by default.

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


@dataclass(frozen=True)
class CollisionPreventionConfig:
    """A LiDAR velocity limiter between the policy (or planner) and the cascaded controller,
    after PX4's Collision Prevention (docs.px4.io, "Collision Prevention": set by the
    minimum distance CP_DIST, negative to disable; the vehicle slows as it nears an obstacle,
    stops at CP_DIST from it, and may still move along or away from it). Not in the paper; off
    by default. `mjxnav.sim.safety.limit_command` is the algorithm: every beam that sees an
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
class CurriculumConfig:
    """Prioritized level replay over the procedural layouts (`mjxnav.task.curriculum`; Jiang,
    Grefenstette and Rocktaschel 2021, "Prioritized Level Replay", arXiv:2010.03934). Not in
    the paper; off by default (`replay_prob` 0), and then the environment runs the program it
    ran before the curriculum existed: every episode in a fresh layout."""

    replay_prob: float = 0.0
    """Probability that a reset replays a buffered layout instead of drawing a fresh one (0: off)."""
    buffer_size: int = 16
    """Layouts each environment keeps, with their scores and staleness."""
    temperature: float = 0.1
    """PLR's beta: rank prioritization weights (1 / rank) ** (1 / temperature) (0.1 in PLR)."""
    staleness_weight: float = 0.1
    """PLR's rho: the replay distribution's share given to levels by staleness (0.1 in PLR)."""
    score_ema: float = 0.5
    """Weight of the newest episode in a replayed level's score (1: the newest alone)."""

    def __post_init__(self):
        validate_curriculum(self, "env.curriculum.")

    @property
    def enabled(self) -> bool:
        """Whether resets may replay buffered layouts (else every layout is fresh)."""
        return self.replay_prob > 0


@dataclass(frozen=True)
class EnvConfig:
    """The navigation task: arena, sensor, controller, reward and episode."""

    scenario: str = "random"
    """A scenario name of `mjxnav.scenarios` (built in: 6x6, 9x9, 12x12, open, random,
    env1..env4) or a weighted mix such as "6x6:1,random:3"; every reset draws from it."""
    backend: Backend = "mjx"
    """Physics backend: "mjx" (mujoco.mjx, the reference) or "rigid" (hand-written, faster)."""
    substep_unroll: int = 4
    """Physics substeps unrolled per iteration of the control period's substep loop (lax.scan's
    `unroll`, either backend), 1 to `substeps`: 1 a rolled loop, 4 each attitude period's
    substeps, 20 the whole period. The same arithmetic; compile time and speed differ."""
    mjx_trim: bool = False
    """Backend "mjx": step MuJoCo on the vehicle alone (`mjxnav.sim.vehicle.trimmed_model`: no
    arena, visual geoms or cameras, passive forces off), so a substep computes no geometry
    nothing reads; the same dynamics (tested against C mj_step). `NavEnv.physics_model` is then
    None; the obstacles stay in the layout, which the LiDAR and the collision test read."""
    mjx_impl: Literal["jax", "warp"] = "jax"
    """Backend "mjx": MJX's implementation, "jax" or "warp" (MuJoCo Warp, `mujoco.mjx`'s
    impl="warp"; needs warp-lang, the `cuda` extra, an NVIDIA GPU or the CPU, `mjx_trim` on and
    randomization off: it steps one shared model)."""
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
    """Frame of the policy's horizontal vectors (`mjxnav.task.observation`): "world" (the paper's
    as printed) gives the goal offset, the velocity and the action (velocity command) in the
    world frame; "heading" gives all three in the vehicle's heading frame (the LiDAR's):
    observed goal offset and velocity turned by minus the estimated yaw, the action turned by
    plus the yaw into the world-frame command. Then the scan and the rest of the observation
    agree whatever the heading: a vehicle off its heading by an angle flies as one on it in
    the arena turned by minus that angle about it (equivariance). Not in the paper."""
    scan_memory_frames: int = 0
    """Earlier LiDAR scans the observation also holds (`mjxnav.task.observation.ScanMemory`),
    each pooled to the nearest range of every sector of scan_memory_beams beams; 0 (the paper's
    observation) holds the present scan only. Not in the paper: it keeps an obstacle passed at
    the side in the observation after it has left for the rear 90 degrees the LiDAR misses."""
    scan_memory_period_steps: int = 5
    """Control steps between the remembered scans (the newest is this old): 5 steps is 0.1 s."""
    scan_memory_beams: int = 9
    """Beams per sector of a remembered scan (9 of the 417 give 47 sectors, 5.8 degrees each,
    as `PPOConfig.pool_beams` does for the present scan)."""
    exact_final_obs: bool = False
    """Rescan the LiDAR for info["final_obs"] on the step an episode ends, instead of reusing
    the previous step's scan (a second scan per step, for exact truncation bootstraps)."""
    layout_draw: Literal["step", "rollout"] = "step"
    """Auto-resets draw layouts every "step" or once per "rollout" (`mjxnav.task.autoreset`)."""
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
    curriculum: CurriculumConfig = field(default_factory=CurriculumConfig)
    """Prioritized level replay of the layouts the policy fails; off by default."""

    def __post_init__(self):
        validate_env(self)

    @property
    def substeps(self) -> int:
        """Physics substeps per control period."""
        return int(round(self.control_period_s / self.physics_dt_s))

    @property
    def privileged_size(self) -> int:
        """Length of `info["privileged"]` (`mjxnav.task.env.PRIVILEGED_FEATURES`)."""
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
    (conv_channels, conv_kernels, conv_strides; `mjxnav.learn.networks`), whose features are the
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
    """Give the critic, besides the observation, `mjxnav.task.env.PRIVILEGED_FEATURES` read from the
    layout (shortest-path distance to the goal, where the gap is, the clearance, the time left):
    an asymmetric actor-critic. The actor, and so the deployed policy, sees the observation only."""
    action_variance: float = 0.6
    """Variance of each action component (Eq. 1: 0.6 I, so std ~0.775); initial value if learned."""
    collision_budget: float = -1.0
    """Collisions per episode the policy may keep, a constraint the learner enforces with a
    Lagrangian multiplier charged per collision on top of k_obs (`mjxnav.learn.constraint`);
    in [0, 1]. Negative (the default): off, the paper's fixed k_obs only."""
    collision_multiplier_init: float = 0.0
    """The multiplier at the start of a run (reward per collision, >= 0)."""
    collision_multiplier_lr: float = 5.0
    """The multiplier's ascent step per unit of (collision rate - budget) per iteration."""
    collision_multiplier_max: float = 50.0
    """Upper bound of the multiplier (reward per collision)."""
    total_timesteps: int = 2_000_000
    """Environment steps to train for (Table 1: 2e8)."""
    actor_frozen_iterations: int = 0
    """First iterations that train the critic only (the actor and log-std kept), e.g. from --init-policy."""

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
    eval_warmup: bool = True
    """Compile the evaluation in a background thread while the first chunk trains (by flying
    the initial policy once), so the first evaluation does not wait for its compilation."""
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
    init_policy: str = ""
    """A policy (run dir or policy.json, e.g. `mjxnav.distill`'s) whose actor and log-std start the run."""

    def __post_init__(self):
        validate(self)
