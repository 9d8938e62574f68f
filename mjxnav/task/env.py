"""`NavEnv`: the paper's navigation task as a brax environment.

Single-environment code (batch it with `jax.vmap`): `reset(key) -> State`,
`step(state, action) -> State`, `observation_size == 423`, `action_size == 2`.

Action: two numbers, clipped to [-1, 1] (NaN read as 0), times `max_speed_cmd_mps` (3 m/s):
the horizontal velocity command (vx, vy) in the world frame that the cascaded controller
tracks for one 0.02 s control period (20 physics substeps of 1 ms). With
`EnvConfig.obs_frame == "heading"` the action is in the vehicle's heading frame instead, turned
into the world frame by the vehicle's yaw at the start of the control period (`_command`).

Observation (423 values, each in [-1, 1]), laid out by `mjxnav.task.observation.layout(config)`
(`env.obs_layout`), which builds it here and which every consumer decodes it with:
- `goal` [0:2]   (goal - position) / goal_scale_m (15 m), world frame, clipped;
- `velocity` [2:4]   (vx, vy) / velocity_scale_mps (5 m/s), world frame, clipped;
- `lidar` [4:421] LiDAR ranges r as 2 r / range_m - 1 (so -1 is contact and +1 is nothing in 5 m);
- `prev_action` [421:423] the previous action (the clipped policy output, zero after a reset).
With `obs_frame == "heading"` the goal offset and the velocity are turned by minus the
vehicle's yaw into its heading frame (the frame of the LiDAR fan and of the action); the
previous action stays as the policy emitted it (`mjxnav.task.observation` says which yaw and why).

Episodes end on collision (termination: the footprint of radius
`ArenaConfig.vehicle_radius_m` touches a wall or cylinder, the vehicle leaves the arena's
flight region, drops below `min_altitude_m` or climbs above `max_altitude_m`) or after
`episode_steps` steps (truncation: `info["truncation"] == 1`, and learners should bootstrap
from `info["final_obs"]`). The environment resets itself on the step an episode ends, drawing a
*fresh* layout, start and goal; brax's AutoResetWrapper would replay the first one forever, so
`step` refuses to run under it (for brax's trainer use `mjxnav.brax_training_wrap`). `state.obs`
is then the new episode's first observation, and
`info["final_obs"]` the last observation of the episode that ended (its LiDAR part is the
scan of the step before, which saves a second scan per step; set `EnvConfig.exact_final_obs`
to rescan). On other steps `final_obs` equals `obs`. Likewise `info["final_position"]` and
`info["final_velocity"]` (3,) and `info["final_yaw"]` (rad, the heading) hold the vehicle's state
at the end of the step, before any reset.
Keys that a wrapper adds to `info` or `metrics` pass through `step` unchanged.

Privileged information (never in `obs`): `info["privileged"]` (`PRIVILEGED_FEATURES`) of the
state `obs` describes, `info["final_privileged"]` of the one `final_obs` describes. The reward
weights and thresholds live in `info["reward_weights"]` (keyed by `rewards.WEIGHTS`, set from
the config at `reset` and kept across auto-resets), so a sweep can give each member its own.

Metrics: `reward/<term>` for the five terms of Eq. 2 and R_clear every step; `episode/done` marks the step
an episode ended, and on that step `episode/*` describe it: return, length, success (the goal
was reached and the vehicle is inside its radius at the end), collision, timeout, reached,
time_to_goal_s (of the first reach; 0 if never), path_length_m, mean_speed_mps,
lidar_utilization (share of beams under 5 m, averaged over the episode) and
min_clearance_m (least distance between the footprint and any obstacle).

Domain randomization (`EnvConfig.randomization`, off by default; `mjxnav.task.randomize` says what
each perturbation does): each episode draws a `randomize.Perturbation`, kept in
`info["perturbation"]`, and its random processes (gust, estimate biases, latency pipelines) run
in `info["processes"]`. With it off, neither key exists and the step is the nominal program.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
from brax.envs.base import Env, State

from mjxnav.config import EnvConfig
from mjxnav.sim import arena, lidar, safety
from mjxnav.sim.quadrotor import Quadrotor
from mjxnav.sim.rotations import quat_yaw
from mjxnav.task import observation, randomize, rewards

PRIVILEGED_FEATURES = ("path_distance", "wall_dx", "window_lo_dy", "window_hi_dy", "must_cross",
                       "clearance", "time_left")
"""What `info["privileged"]` holds, for an asymmetric critic (`PPOConfig.privileged_critic`),
each scaled to about [-1, 1]: the shortest-path distance to the goal through the gap
(`arena.path_distance`) / goal_scale_m; the interior wall's x and the gap's two ends (shrunk by
`RewardConfig.path_margin_m`) relative to the vehicle / goal_scale_m; 1 if the gap still has to
be passed; the footprint's clearance / LiDAR range; the share of the episode's steps left."""

EPISODE_METRICS = ("return", "length", "success", "collision", "timeout", "reached",
                   "time_to_goal_s", "path_length_m", "mean_speed_mps", "lidar_utilization",
                   "min_clearance_m")
"""Per-episode figures, logged as episode/<name> on the step the episode ends."""


# ------------------------------------------------------------------------- stages of step
# Pure, jittable pieces of `NavEnv.step` (single environment; vmap for batches), public so that
# a benchmark or a test can run one stage alone on exactly the code the step runs.


def footprint_clearance(config: EnvConfig, layout: arena.Layout, xy: jax.Array) -> jax.Array:
    """Distance (m) between the vehicle's footprint (radius `ArenaConfig.vehicle_radius_m`) at
    `xy` (2,) and the nearest wall or cylinder of `layout`; negative where they overlap."""
    return arena.distance_to_obstacles(layout, xy) - config.arena.vehicle_radius_m


def shaping_distance(config: EnvConfig, layout: arena.Layout, xy: jax.Array) -> jax.Array:
    """The distance to the goal that R_dis is paid on: straight-line, or along the shortest
    path through the gap (`RewardConfig.distance_mode == "path"`)."""
    if config.reward.distance_mode == "path":
        return arena.path_distance(layout, xy, config.reward.path_margin_m)
    return jnp.linalg.norm(layout.goal - xy)


def collision(config: EnvConfig, layout: arena.Layout, position: jax.Array, velocity: jax.Array,
              clearance_m: jax.Array) -> jax.Array:
    """Whether the episode ends in a collision: the footprint touches an obstacle
    (`clearance_m < 0`, from `footprint_clearance`), the vehicle at `position` (3,) leaves the
    arena's flight region or its altitude band, or its position or `velocity` (3,) is not
    finite."""
    xy, altitude = position[:2], position[2]
    finite = jnp.all(jnp.isfinite(position)) & jnp.all(jnp.isfinite(velocity))
    return ((clearance_m < 0) | ~arena.in_bounds(layout, xy) | (altitude < config.min_altitude_m)
            | (altitude > config.max_altitude_m) | ~finite)


class StepOutcome(NamedTuple):
    """What the vehicle's state at the end of a control period means (`step_outcome`)."""

    shaping_dist: jax.Array
    """`shaping_distance` at the new position, m."""
    inside: jax.Array
    """The vehicle is inside the goal radius."""
    entered_first: jax.Array
    """It entered the goal radius for the first time this episode on this step."""
    left: jax.Array
    """It left the goal radius after having reached it."""
    reached: jax.Array
    """It has reached the goal this episode (on this step or before)."""
    step: jax.Array
    """Steps of the episode so far, this one included."""
    clearance: jax.Array
    """`footprint_clearance`, m."""
    collided: jax.Array
    """`collision`: the episode terminates."""
    truncated: jax.Array
    """The episode hit its time limit without a collision."""
    done: jax.Array
    """collided | truncated."""
    terms: dict
    """The reward terms (`rewards.TERMS`), NaN read as 0."""
    reward: jax.Array
    """Their sum."""


def step_outcome(config: EnvConfig, layout: arena.Layout, position: jax.Array,
                 velocity: jax.Array, info: dict) -> StepOutcome:
    """Goal events, collision and time-limit tests and the reward of the step that left the
    vehicle at `position`, `velocity` (3,) world frame, in the episode `info` describes before
    the step (it reads "prev_dist", "prev_velocity", "inside", "reached", "step" and
    "reward_weights"). `NavEnv.step` runs exactly this."""
    xy, velocity_xy = position[:2], velocity[:2]
    dist = jnp.linalg.norm(layout.goal - xy)
    shaping_dist = shaping_distance(config, layout, xy)
    inside = dist < config.goal_radius_m
    entered_first = inside & ~info["reached"]
    left = ~inside & info["inside"] & info["reached"]
    reached = info["reached"] | inside
    step = info["step"] + 1
    clearance = footprint_clearance(config, layout, xy)
    weights = info["reward_weights"]
    clearance_ahead = footprint_clearance(config, layout,
                                          xy + velocity_xy * weights["clear_lookahead_s"])
    collided = collision(config, layout, position, velocity, clearance)
    truncated = (step >= config.episode_steps) & ~collided
    done = collided | truncated

    terms = rewards.reward_terms(
        config.reward, prev_dist_m=info["prev_dist"], dist_m=shaping_dist,
        velocity_xy=velocity_xy, prev_velocity_xy=info["prev_velocity"],
        entered_first=entered_first, left=left, collided=collided,
        timed_out_unreached=truncated & ~reached, clearance_m=clearance,
        clearance_ahead_m=clearance_ahead, weights=weights)
    terms = {k: jnp.nan_to_num(v) for k, v in terms.items()}
    reward = sum(terms.values())
    return StepOutcome(shaping_dist=shaping_dist, inside=inside, entered_first=entered_first,
                       left=left, reached=reached, step=step, clearance=clearance,
                       collided=collided, truncated=truncated, done=done, terms=terms,
                       reward=reward)


def lidar_ranges(config: EnvConfig, layout: arena.Layout, position: jax.Array, quat: jax.Array,
                 key: jax.Array | None, perturbation: randomize.Perturbation | None = None
                 ) -> jax.Array:
    """The LiDAR scan (num_beams,) m that the observation holds, of the vehicle at `position`
    (3,) with attitude `quat` in `layout`: `lidar.scan` at its heading, and with
    `EnvConfig.randomization` on, the episode's `perturbation` (required then) applied to the
    heading and the ranges."""
    # The barrier keeps XLA from constant-folding scans of fixed layouts (the walls of the
    # 6x6 arena, say) at compile time: slow to fold, and nothing to gain at run time.
    layout = jax.lax.optimization_barrier(layout)
    yaw, lidar_cfg = quat_yaw(quat), config.lidar
    rz = config.randomization
    if not rz.enabled:
        return lidar.scan(layout, position[:2], yaw, lidar_cfg, key)
    if perturbation is None:
        raise ValueError("with env.randomization on, the scan needs the episode's perturbation")
    p = perturbation
    ranges = lidar.scan(layout, position[:2], randomize.scan_yaw(yaw, p), lidar_cfg, key)
    if rz.lidar_ground_hits:
        ranges = randomize.ground_hits(ranges, quat, position[2], p, lidar_cfg)
    return randomize.corrupt_scan(ranges, jax.random.fold_in(key, 1), p, lidar_cfg)


class NavEnv(Env):
    """Mapless LiDAR navigation of a quadrotor to a goal (see the module docstring)."""

    def __init__(self, config: EnvConfig | None = None):
        self.config = config or EnvConfig()
        assert self.config.privileged_size == len(PRIVILEGED_FEATURES)
        cfg = self.config
        self._sample_layout = arena.sampler(cfg.scenario, cfg.arena)
        # One model with every wall and cylinder slot, compiled once; each environment writes
        # its own layout into its copy of the geom arrays.
        mj_model = mujoco.MjModel.from_xml_string(
            arena.to_mjcf(arena.empty_layout(cfg.arena), cfg.arena,
                          cfg.control.flight_height_m, cfg.goal_radius_m))
        self.vehicle = Quadrotor(mj_model, cfg)
        self.geom_ids = arena.obstacle_geom_ids(self.vehicle.mj_model, cfg.arena)
        self.obs_layout = observation.layout(cfg)
        """Where each field of the observation lies and how it is encoded (mjxnav.task.observation)."""
        # Chosen at build time: None runs the nominal program, untouched.
        self._randomization = cfg.randomization if cfg.randomization.enabled else None
        self._memory = (self.obs_layout.field("scan_memory") if cfg.scan_memory_frames
                        else None)
        """The observation's `ScanMemory` field, or None (the paper's observation)."""

    # --------------------------------------------------------------------- brax interface

    @property
    def observation_size(self) -> int:
        return self.obs_layout.size

    @property
    def privileged_size(self) -> int:
        """Length of info["privileged"], for an asymmetric critic."""
        return len(PRIVILEGED_FEATURES)

    @property
    def action_size(self) -> int:
        return 2

    @property
    def backend(self) -> str:
        return self.config.backend

    @property
    def dt(self) -> float:
        """Control period, s."""
        return self.config.control_period_s

    def reset(self, rng: jax.Array) -> State:
        """A new episode in a layout drawn from the configured arena."""
        k_layout, k_episode = jax.random.split(rng)
        return self.reset_to(self._sample_layout(k_layout), k_episode)

    def reset_to(self, layout: arena.Layout, rng: jax.Array,
                 perturbation: randomize.Perturbation | None = None) -> State:
        """A new episode in the given layout (evaluation uses this for held-out layouts).
        `perturbation` fixes this episode's perturbation instead of drawing it from
        `EnvConfig.randomization`, which must be on (later episodes draw)."""
        k_scan, k_next = jax.random.split(rng)
        phys, kin, info = self._begin(layout, k_next, perturbation)
        ranges = self._scan(layout, kin, k_scan, info)
        info, memory = self._remember(info, ranges, jnp.bool_(True))
        obs = self._observe(layout, kin, info["prev_action"], ranges, info, memory)
        info, obs = self._delay_observation(info, obs, jnp.bool_(True))
        info["final_obs"] = obs
        info["privileged"] = self._privileged(layout, kin, info["step"])
        info["final_privileged"] = info["privileged"]
        info["reward_weights"] = rewards.weights_of(self.config.reward)
        f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        metrics = {f"reward/{t}": f32(0.0) for t in rewards.TERMS}
        metrics["episode/done"] = f32(0.0)
        metrics.update({f"episode/{m}": f32(0.0) for m in EPISODE_METRICS})
        return State(pipeline_state=phys, obs=obs, reward=f32(0.0), done=f32(0.0),
                     metrics=metrics, info=info)

    def step(self, state: State, action: jax.Array) -> State:
        """One 0.02 s control period under the velocity command `action` (see module doc)."""
        cfg = self.config
        info = state.info
        if "first_obs" in info:
            raise ValueError("NavEnv resets itself with a fresh layout; brax's AutoResetWrapper "
                             "would replay each environment's first one: train with "
                             "wrap_env_fn=mjxnav.brax_training_wrap (see mjxnav/brax_training.py)")
        layout = info["layout"]
        k_layout, k_begin, k_scan, k_final, k_next = jax.random.split(info["rng"], 5)

        action = jnp.clip(jnp.nan_to_num(jnp.asarray(action, jnp.float32), nan=0.0), -1.0, 1.0)
        info, flown = self._delay_action(info, action)
        command = self._command(state.pipeline_state, flown,
                                self._ranges_of(self._last_sensed(state)))
        phys, ctrl = self.vehicle.control_period(state.pipeline_state, info["ctrl"], command,
                                                 self.physics_model(layout), self._disturbance(info))
        kin = self.vehicle.kinematics(phys)

        xy, velocity = kin.position[:2], kin.velocity[:2]
        out = step_outcome(cfg, layout, kin.position, kin.velocity, info)
        shaping_dist, inside, entered_first = out.shaping_dist, out.inside, out.entered_first
        reached, step, clearance = out.reached, out.step, out.clearance
        collided, truncated, done = out.collided, out.truncated, out.done
        terms, reward = out.terms, out.reward

        first_reach = jnp.where(entered_first & (info["first_reach_step"] < 0), step,
                                info["first_reach_step"])
        stepped_info = {
            **info,
            "ctrl": ctrl,
            "step": step,
            "prev_action": action,
            "prev_xy": jnp.nan_to_num(xy),
            "prev_velocity": jnp.nan_to_num(velocity),
            "prev_dist": jnp.nan_to_num(shaping_dist),
            "inside": inside,
            "reached": reached,
            "first_reach_step": first_reach,
            "episode_return": info["episode_return"] + reward,
            "path_length": info["path_length"] + jnp.nan_to_num(jnp.linalg.norm(xy - info["prev_xy"])),
            "speed_sum": info["speed_sum"] + jnp.nan_to_num(jnp.linalg.norm(velocity)),
            "min_clearance": jnp.minimum(info["min_clearance"], clearance),
        }
        stepped_info.update(self._advance_processes(info, k_next))

        # Auto-reset with a fresh layout, start and goal, computed for every environment and
        # selected where done, so the traced step stays branch-free under vmap. One LiDAR scan
        # then serves the continuing episodes and the new ones alike.
        fresh_phys, fresh_kin, fresh_info = self._begin(self._sample_layout(k_layout), k_begin)
        pick = lambda new, old: jax.tree_util.tree_map(  # noqa: E731
            lambda a, b: jnp.where(done, a, b), new, old)
        # Keys a wrapper added to info (brax's EpisodeWrapper, say) pass through unchanged.
        next_info = {**stepped_info, **pick(fresh_info, {k: stepped_info[k] for k in fresh_info})}
        next_kin = pick(fresh_kin, kin)
        ranges = self._scan(next_info["layout"], next_kin, k_scan, next_info)
        next_info, memory = self._remember(next_info, ranges, next_info["step"] == 0)
        obs = self._observe(next_info["layout"], next_kin, next_info["prev_action"], ranges,
                            next_info, memory)
        next_info, obs = self._delay_observation(next_info, obs, next_info["step"] == 0)

        # The ended episode's last observation, for bootstrapping truncations. By default its
        # LiDAR part is the previous step's scan (the vehicle moved at most 8.5 cm since),
        # which saves a second scan per step; EnvConfig.exact_final_obs rescans instead.
        if cfg.exact_final_obs:
            final_ranges = self._scan(layout, kin, k_final, stepped_info)
        else:
            final_ranges = jnp.where(done, self._ranges_of(self._last_sensed(state)), ranges)
        _, ended_memory = self._remember(stepped_info, final_ranges, False)
        _, ended_obs = self._delay_observation(
            stepped_info, self._observe(layout, kin, action, final_ranges, stepped_info,
                                        ended_memory), False)
        final_obs = jnp.where(done, ended_obs, obs)

        utilization = info["utilization_sum"] + lidar.utilization(final_ranges, cfg.lidar)
        next_info["utilization_sum"] = jnp.where(done, 0.0, utilization)
        next_info["rng"] = k_next
        next_info["truncation"] = truncated.astype(jnp.float32)
        next_info["final_obs"] = final_obs
        next_info["privileged"] = self._privileged(next_info["layout"], next_kin, next_info["step"])
        next_info["final_privileged"] = jnp.where(
            done, self._privileged(layout, kin, step), next_info["privileged"])
        next_info["final_position"] = jnp.nan_to_num(kin.position)
        next_info["final_velocity"] = jnp.nan_to_num(kin.velocity)
        next_info["final_yaw"] = jnp.nan_to_num(self._heading(kin))

        steps_f = step.astype(jnp.float32)
        # Metrics a wrapper added (brax's EvalWrapper: "reward") keep their place in the
        # pytree, so a scan over steps sees the same structure; the wrapper updates them.
        metrics = {**state.metrics, **{f"reward/{t}": v for t, v in terms.items()}}
        metrics.update({
            "episode/done": done.astype(jnp.float32),
            "episode/return": stepped_info["episode_return"],
            "episode/length": steps_f,
            "episode/success": (truncated & inside).astype(jnp.float32),
            "episode/collision": collided.astype(jnp.float32),
            "episode/timeout": (truncated & ~inside).astype(jnp.float32),
            "episode/reached": reached.astype(jnp.float32),
            "episode/time_to_goal_s": jnp.maximum(first_reach, 0).astype(jnp.float32)
            * cfg.control_period_s,
            "episode/path_length_m": stepped_info["path_length"],
            "episode/mean_speed_mps": stepped_info["speed_sum"] / steps_f,
            "episode/lidar_utilization": utilization / steps_f,
            "episode/min_clearance_m": stepped_info["min_clearance"],
        })
        return state.replace(
            pipeline_state=pick(fresh_phys, phys),
            obs=obs,
            reward=reward,
            done=done.astype(jnp.float32),
            metrics=metrics,
            info=next_info,
        )

    def physics_model(self, layout: arena.Layout):
        """The mjx.Model an environment in `layout` steps its vehicle on: the shared model with
        the layout's obstacles written into its geoms (backend "mjx"), or None (rigid)."""
        if self.config.backend != "mjx":
            return None
        return arena.write_geoms(self.vehicle.mjx_model, layout, self.geom_ids,
                                 self.config.arena)

    def _begin(self, layout: arena.Layout, rng: jax.Array,
               perturbation: randomize.Perturbation | None = None):
        """Physics state, kinematics and info of a new episode in `layout`, before any scan;
        with randomization on, the episode's perturbation is `perturbation` or a fresh draw."""
        cfg = self.config
        rz = self._randomization
        start = jnp.concatenate([layout.start, jnp.array([cfg.control.flight_height_m])])
        if rz is None:
            if perturbation is not None:
                raise ValueError("a perturbation needs env.randomization on (some range nonzero)")
            phys, ctrl = self.vehicle.init(start, layout.start_yaw)
        else:
            k_draw, k_start = jax.random.split(jax.random.fold_in(rng, 1))
            p = randomize.draw(k_draw, rz) if perturbation is None else perturbation
            velocity = jnp.concatenate([p.start_velocity_mps, jnp.zeros(1, jnp.float32)])
            phys, ctrl = self.vehicle.init(start, layout.start_yaw + p.yaw_offset_rad, velocity)
        kin = self.vehicle.kinematics(phys)
        dist = jnp.linalg.norm(layout.goal - kin.position[:2])
        inside = dist < cfg.goal_radius_m
        f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        info = {
            "rng": rng,
            "layout": layout,
            "ctrl": ctrl,
            "step": jnp.zeros((), jnp.int32),
            "prev_action": jnp.zeros(2, jnp.float32),
            "prev_xy": kin.position[:2],
            "prev_velocity": kin.velocity[:2],
            "prev_dist": self._shaping_distance(layout, kin.position[:2]),
            "inside": inside,
            "reached": inside,
            "first_reach_step": jnp.where(inside, 0, -1).astype(jnp.int32),
            "episode_return": f32(0.0),
            "path_length": f32(0.0),
            "speed_sum": f32(0.0),
            "utilization_sum": f32(0.0),
            "min_clearance": self._clearance(layout, kin),
            "truncation": f32(0.0),
            "final_obs": jnp.zeros(self.observation_size, jnp.float32),
            "final_position": kin.position,
            "final_velocity": kin.velocity,
            "final_yaw": self._heading(kin),
        }
        if rz is not None:
            info["perturbation"] = p
            info["processes"] = randomize.start(k_start, p, rz, self._sensed_size)
        if self._memory is not None:  # filled from the episode's first scan (_remember)
            info["scan_history"] = jnp.zeros((self._memory.length, self._memory.sectors),
                                             jnp.float32)
        return phys, kin, info

    # ------------------------------------------------------------- domain randomization
    # Each of these is the identity (or None) when randomization is off, decided at build time.

    @property
    def _sensed_size(self) -> int:
        """The observation's sensed part: goal offset, velocity and ranges (not prev. action)."""
        return self.obs_layout.sensed_size

    def _delay_action(self, info: dict, action: jax.Array) -> tuple[dict, jax.Array]:
        """(info, the action the controller flies this step) under action latency."""
        if self._randomization is None:
            return info, action
        proc, flown = randomize.delay_action(info["processes"], info["perturbation"], action)
        return {**info, "processes": proc}, flown

    def _disturbance(self, info: dict):
        """The vehicle's `quadrotor.Disturbance` for this step, None when off."""
        if self._randomization is None:
            return None
        return randomize.disturbance(info["perturbation"], info["processes"], self._randomization,
                                     self.vehicle.params.mass_kg)

    def _advance_processes(self, info: dict, key: jax.Array) -> dict:
        """{"processes": advanced one step} (empty when off)."""
        if self._randomization is None:
            return {}
        return {"processes": randomize.advance(jax.random.fold_in(key, 1), info["processes"],
                                               info["perturbation"], self._randomization,
                                               self.config.control_period_s)}

    def _delay_observation(self, info: dict, obs: jax.Array, fresh) -> tuple[dict, jax.Array]:
        """(info, the observation the policy gets) under observation latency: the sensed part
        lags, the previous action is current. `fresh` marks an episode's first observation."""
        if self._randomization is None:
            return info, obs
        n = self._sensed_size
        proc, sensed = randomize.delay_observation(info["processes"], info["perturbation"],
                                                   obs[:n], fresh)
        return {**info, "processes": proc}, jnp.concatenate([sensed, obs[n:]])

    def _last_sensed(self, state: State) -> jax.Array:
        """The newest sensed observation before this step (undelayed)."""
        if self._randomization is None:
            return state.obs
        return state.info["processes"].obs_history[0]

    # ------------------------------------------------------------------------- internals

    def _scan(self, layout, kin, key, info):
        return lidar_ranges(self.config, layout, kin.position, kin.quat, key,
                            info.get("perturbation"))

    def _clearance(self, layout, kin):
        """Distance between the footprint and the nearest obstacle (negative: overlapping)."""
        return footprint_clearance(self.config, layout, kin.position[:2])

    def _shaping_distance(self, layout, xy):
        """The distance R_dis is paid on: straight-line, or along the path (distance_mode)."""
        return shaping_distance(self.config, layout, xy)

    def _privileged(self, layout, kin, step):
        """`PRIVILEGED_FEATURES` (7,) of the vehicle in `layout` after `step` steps."""
        cfg = self.config
        xy = kin.position[:2]
        scale = cfg.goal_scale_m
        lo, hi, _ = arena.crossing_windows(layout, cfg.reward.path_margin_m)
        wall_x = layout.gap[0]
        must_cross = layout.has_gap & ((xy[0] - wall_x) * (layout.goal[0] - wall_x) < 0)
        has = layout.has_gap.astype(jnp.float32)
        features = jnp.stack([
            arena.path_distance(layout, xy, cfg.reward.path_margin_m) / scale,
            has * (wall_x - xy[0]) / scale,
            has * (lo[0] - xy[1]) / scale,
            has * (hi[0] - xy[1]) / scale,
            must_cross.astype(jnp.float32),
            self._clearance(layout, kin) / cfg.lidar.range_m,
            1.0 - step.astype(jnp.float32) / cfg.episode_steps,
        ])
        return jnp.clip(jnp.nan_to_num(features), -1.0, 1.0)

    def _ranges_of(self, obs):
        """The LiDAR ranges (m) held in an observation."""
        return self.obs_layout.decode(obs, "lidar")

    def _heading(self, kin):
        """The vehicle's estimated yaw (rad), the heading frame's: the body's (the attitude
        estimate is exact; the LiDAR's mounting offset is an error the vehicle does not know)."""
        return quat_yaw(kin.quat)

    def _command(self, phys, action, ranges):
        """The world-frame velocity command (2,) m/s of an action (2,) in the observation's
        frame, turned by the yaw at the start of the control period (physics state `phys`),
        and with `EnvConfig.collision_prevention` on, limited by the newest scan `ranges`
        (`mjxnav.sim.safety`: the flight stack reads the sensor, not the policy's delayed copy)."""
        cfg = self.config
        kin = self.vehicle.kinematics(phys)
        heading = self._heading(kin)
        command = self.obs_layout.command_to_world(action, heading, jnp) * cfg.max_speed_cmd_mps
        return safety.limit_command(cfg.collision_prevention, cfg.lidar, command, ranges, heading,
                                    kin.velocity[:2], jnp)

    def _remember(self, info, ranges, fresh):
        """(info with this scan pushed into the scan memory's history, the remembered scans
        (frames * sectors,) m before it), or (info, None) without a memory. `fresh` (an
        episode's first scan) starts the history from `ranges`."""
        m = self._memory
        if m is None:
            return info, None
        history = jnp.where(fresh, m.start(ranges, jnp), info["scan_history"])
        return {**info, "scan_history": m.push(history, ranges, jnp)}, m.read(history)

    def _observe(self, layout, kin, prev_action, ranges, info, memory=None):
        """The undelayed observation; with randomization on, of the state estimate. `memory`:
        the remembered scans (`_remember`), when the observation holds them."""
        position, velocity = kin.position, kin.velocity
        if self._randomization is not None:
            position, velocity = randomize.estimate(position, velocity, info["processes"])
        values = {"goal": layout.goal - position[:2], "velocity": velocity[:2], "lidar": ranges,
                  "prev_action": prev_action}
        if memory is not None:
            values["scan_memory"] = memory
        return self.obs_layout.encode(values, jnp, heading_rad=self._heading(kin))
