"""Field checks of every config section, each raising a one-line `ConfigError`
that names the field and the allowed range."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from mjxnav import scenarios
from mjxnav.config.base import (
    MAX_INT,
    ConfigError,
    _check,
    _finite_fields,
    _literal_fields,
    _positive,
    _range_pair,
)
from mjxnav.config.shapes import conv_output_length

if TYPE_CHECKING:
    from mjxnav.config.distill import DistillConfig
    from mjxnav.config.sections import (
        ArenaConfig,
        CollisionPreventionConfig,
        ControlConfig,
        CurriculumConfig,
        EnvConfig,
        LidarConfig,
        PPOConfig,
        RandomizationConfig,
        RewardConfig,
        TrainConfig,
    )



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
    lo, hi = cfg.clutter_num_cylinders
    _check(0 <= lo <= hi, f"{prefix}clutter_num_cylinders", "0 <= low <= high", cfg.clutter_num_cylinders)
    _check(cfg.clutter_num_boxes >= 0, f"{prefix}clutter_num_boxes", ">= 0", cfg.clutter_num_boxes)
    _check(cfg.clutter_placement_tries >= 1, f"{prefix}clutter_placement_tries", ">= 1",
           cfg.clutter_placement_tries)
    _range_pair(cfg.clutter_cylinder_radius_range_m, f"{prefix}clutter_cylinder_radius_range_m")
    _range_pair(cfg.clutter_box_half_range_m, f"{prefix}clutter_box_half_range_m")
    _range_pair(cfg.narrow_size_range_m, f"{prefix}narrow_size_range_m")
    _range_pair(cfg.narrow_gap_width_range_m, f"{prefix}narrow_gap_width_range_m")
    _range_pair(cfg.narrow_corridor_range_m, f"{prefix}narrow_corridor_range_m")
    _check(cfg.narrow_gap_margin_m >= 0, f"{prefix}narrow_gap_margin_m", ">= 0", cfg.narrow_gap_margin_m)
    _check(cfg.narrow_corridor_range_m[0] > 2 * cfg.vehicle_radius_m + cfg.wall_thickness_m,
           f"{prefix}narrow_corridor_range_m", "wider than the vehicle and a wall",
           cfg.narrow_corridor_range_m)
    fit = 2 * cfg.side_margin_m + cfg.wall_thickness_m + cfg.narrow_corridor_range_m[1]
    _check(cfg.narrow_size_range_m[0] > fit, f"{prefix}narrow_size_range_m",
           f"able to hold two walls, the corridor and two sides (low > {fit:g} m)",
           cfg.narrow_size_range_m)
    widest = max(cfg.narrow_gap_width_range_m[1], 2 * cfg.vehicle_radius_m + cfg.narrow_gap_margin_m)
    _check(cfg.narrow_size_range_m[0] / 2 - widest / 2 >= cfg.narrow_gap_offset_m / 2,
           f"{prefix}narrow_gap_offset_m", "small enough for both gaps to fit their halves",
           cfg.narrow_gap_offset_m)
    lo, hi = cfg.dynamic_num_cylinders
    _check(0 <= lo <= hi, f"{prefix}dynamic_num_cylinders", "0 <= low <= high", cfg.dynamic_num_cylinders)
    _range_pair(cfg.dynamic_cylinder_radius_range_m, f"{prefix}dynamic_cylinder_radius_range_m")
    _range_pair(cfg.dynamic_speed_range_mps, f"{prefix}dynamic_speed_range_mps")
    _check(cfg.dynamic_placement_tries >= 1, f"{prefix}dynamic_placement_tries", ">= 1",
           cfg.dynamic_placement_tries)
    _check(cfg.dynamic_start_clear_s >= 0, f"{prefix}dynamic_start_clear_s", ">= 0",
           cfg.dynamic_start_clear_s)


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


def validate_curriculum(cfg: CurriculumConfig, prefix: str = "curriculum.") -> None:
    """Raise ValueError naming the first out-of-range field of a CurriculumConfig."""
    _finite_fields(cfg, prefix)
    _check(0 <= cfg.replay_prob <= 1, f"{prefix}replay_prob", "in [0, 1] (0: off)",
           cfg.replay_prob)
    whole = isinstance(cfg.buffer_size, int) and not isinstance(cfg.buffer_size, bool)
    _check(whole and 1 <= cfg.buffer_size <= 1024, f"{prefix}buffer_size",
           "a whole number in [1, 1024]", cfg.buffer_size)
    _check(0.01 <= cfg.temperature <= 100, f"{prefix}temperature", "in [0.01, 100]",
           cfg.temperature)
    _check(0 <= cfg.staleness_weight <= 1, f"{prefix}staleness_weight", "in [0, 1]",
           cfg.staleness_weight)
    _check(0 < cfg.score_ema <= 1, f"{prefix}score_ema", "in (0, 1]", cfg.score_ema)


def validate_control(cfg: ControlConfig, prefix: str = "control.") -> None:
    """Raise ValueError naming the first out-of-range field of a ControlConfig (whose loop rates
    `check_control_rates` checks against a physics step, which the section alone does not know)."""
    _finite_fields(cfg, prefix)
    _positive(cfg, prefix, "flight_height_m", "velocity_rate_hz", "attitude_rate_hz", "rate_rate_hz",
              "max_vz_mps")
    _check(0 < cfg.max_tilt_deg < 90, f"{prefix}max_tilt_deg", "in (0, 90)", cfg.max_tilt_deg)
    for name in ("vel_p_xy", "vel_i_xy", "vel_d_xy", "vel_i_limit_mps2", "pos_p_z", "vel_p_z",
                 "vel_i_z", "vel_i_limit_z_mps2", "rate_i_limit"):
        v = getattr(cfg, name)
        _check(v >= 0 and math.isfinite(v), f"{prefix}{name}", ">= 0", v)
    for name in ("att_p", "rate_p", "rate_i", "rate_d", "max_rate_dps"):
        v = getattr(cfg, name)
        _check(len(v) == 3 and all(x >= 0 and math.isfinite(x) for x in v), f"{prefix}{name}",
               "three values >= 0 (roll, pitch, yaw)", v)


def check_control_rates(cfg: ControlConfig, physics_dt_s: float, prefix: str = "control.") -> None:
    """Raise ValueError unless every loop rate of `cfg` divides the physics rate 1 / physics_dt_s
    (of the EnvConfig, or of the compiled model the controller runs on)."""
    physics_hz = 1.0 / physics_dt_s
    for name in ("velocity_rate_hz", "attitude_rate_hz", "rate_rate_hz"):
        hz = getattr(cfg, name)
        ratio = physics_hz / hz
        _check(hz <= physics_hz and abs(ratio - round(ratio)) < 1e-6, f"{prefix}{name}",
               f"a divisor of the physics rate {physics_hz:g} Hz", hz)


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
    unroll = cfg.substep_unroll
    _check(isinstance(unroll, int) and not isinstance(unroll, bool) and 1 <= unroll <= cfg.substeps,
           f"{prefix}substep_unroll", f"a whole number in [1, substeps={cfg.substeps}]", unroll)
    _check(isinstance(cfg.mjx_trim, bool), f"{prefix}mjx_trim", "true or false", cfg.mjx_trim)
    _check(cfg.mjx_impl == "jax" or (cfg.mjx_trim and not cfg.randomization.enabled),
           f"{prefix}mjx_impl", "jax unless mjx_trim is on and randomization off (MuJoCo Warp "
           "steps one shared model)", cfg.mjx_impl)
    beams = cfg.lidar.num_beams
    for name, low, high in (("scan_memory_frames", 0, 16), ("scan_memory_period_steps", 1, 50),
                            ("scan_memory_beams", 1, beams)):
        v = getattr(cfg, name)
        whole = isinstance(v, int) and not isinstance(v, bool)
        # The sector width matters only with a memory on (then at most the scan's beams).
        _check(whole and low <= v and (v <= high or name == "scan_memory_beams"
                                       and not cfg.scan_memory_frames),
               f"{prefix}{name}", f"a whole number in [{low}, {high}]", v)
    # The sections checked their own fields when they were built; what spans two of them:
    validate_collision_prevention(cfg.collision_prevention, cfg.lidar.range_m,
                                  prefix + "collision_prevention.")
    check_control_rates(cfg.control, cfg.physics_dt_s, prefix + "control.")
    for name in ("velocity_rate_hz", "attitude_rate_hz"):
        period = (1.0 / getattr(cfg.control, name)) / cfg.physics_dt_s
        _check(cfg.substeps % round(period) == 0, f"{prefix}control.{name}",
               f"a rate whose period divides control_period_s={cfg.control_period_s}",
               getattr(cfg.control, name))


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
    _check(cfg.actor_frozen_iterations >= 0, f"{prefix}actor_frozen_iterations", ">= 0",
           cfg.actor_frozen_iterations)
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
    _check(cfg.collision_budget < 0 or cfg.collision_budget <= 1, f"{prefix}collision_budget",
           "in [0, 1] (negative: off)", cfg.collision_budget)
    for name in ("collision_multiplier_init", "collision_multiplier_lr", "collision_multiplier_max"):
        _check(getattr(cfg, name) >= 0, f"{prefix}{name}", ">= 0", getattr(cfg, name))
    _check(cfg.collision_multiplier_init <= cfg.collision_multiplier_max,
           f"{prefix}collision_multiplier_init",
           f"<= collision_multiplier_max ({cfg.collision_multiplier_max})",
           cfg.collision_multiplier_init)
    _literal_fields(cfg, prefix)


def validate(cfg: TrainConfig) -> TrainConfig:
    """Check every field of a TrainConfig; return it unchanged or raise a one-line ValueError."""
    # cfg.env and cfg.ppo checked themselves when built; what spans them and this section's own:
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


def validate_distill(cfg: DistillConfig, prefix: str = "distill.") -> None:
    """Raise ConfigError naming the first out-of-range field of a DistillConfig."""
    _finite_fields(cfg, prefix)
    for name, low in (("iterations", 1), ("episodes_per_iteration", 1), ("dataset_iterations", 1),
                      ("epochs", 1), ("minibatch_size", 1), ("eval_trials", 1), ("eval_every", 0)):
        v = getattr(cfg, name)
        _check(isinstance(v, int) and not isinstance(v, bool) and low <= v <= MAX_INT,
               f"{prefix}{name}", f"a whole number in [{low}, {MAX_INT}]", v)
    _check(0 <= cfg.beta_decay <= 1, f"{prefix}beta_decay", "in [0, 1]", cfg.beta_decay)
    _check(0 <= cfg.student_noise_std <= 1, f"{prefix}student_noise_std", "in [0, 1]",
           cfg.student_noise_std)
    _positive(cfg, prefix, "learning_rate")
    _check(cfg.max_grad_norm >= 0, f"{prefix}max_grad_norm", ">= 0 (0: off)", cfg.max_grad_norm)
    for name in ("seed", "eval_seed"):
        v = getattr(cfg, name)
        _check(isinstance(v, int) and 0 <= v < 2**31, f"{prefix}{name}", "in [0, 2**31)", v)
    _check(cfg.eval_seed != cfg.seed, f"{prefix}eval_seed",
           f"distinct from {prefix}seed (the held-out layouts are not the training layouts)",
           cfg.eval_seed)
