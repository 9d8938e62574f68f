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
`episode_steps` steps (truncation). The environment resets itself on the step an episode ends,
into a *fresh* layout, start and goal (drawn then, or with `EnvConfig.layout_draw="rollout"` at
the last `refresh`: `mjxnav.task.autoreset`; with `EnvConfig.curriculum` on, at times a buffered
one it failed: `mjxnav.task.curriculum`); brax's AutoResetWrapper would replay the first one
forever, so `step` refuses to run under it (for brax's trainer use `mjxnav.brax_training_wrap`).
`state.obs` is then the new episode's first observation.

`state.info` holds what any auto-resetting env gives a learner, and NavEnv's own state:
- `info["truncation"]` 1.0 where the episode hit its time limit (learners bootstrap from
  `info["final_obs"]`, the last observation of the episode that ended; its LiDAR part is the
  scan of the step before, which saves a second scan per step; set `EnvConfig.exact_final_obs`
  to rescan). On other steps `final_obs` equals `obs`;
- `info["privileged"]` (`PRIVILEGED_FEATURES`, never in `obs`) of the state `obs` describes,
  `info["final_privileged"]` of the one `final_obs` describes, for an asymmetric critic;
- `info["nav"]`, a `NavInfo`: the episode's typed state (its fields say what each holds). The
  reward weights and thresholds (`rewards.WEIGHTS`, set at `reset`, kept across auto-resets)
  let a sweep give each member its own.
Keys that a wrapper adds to `info` or `metrics` pass through `step` unchanged.

Metrics: `reward/<term>` for the five terms of Eq. 2 and R_clear every step; `episode/done` marks the step
an episode ended, and on that step `episode/*` describe it: return, length, success (the goal
was reached and the vehicle is inside its radius at the end), collision, timeout, reached,
time_to_goal_s (of the first reach; 0 if never), path_length_m, mean_speed_mps,
lidar_utilization (share of beams under 5 m, averaged over the episode) and
min_clearance_m (least distance between the footprint and any obstacle).

Stages chosen at build time: the obstacle motion (issue 39's `dynamic`; `mjxnav.sim.motion.stage`,
from the scenario or `NavEnv(config, moving=...)`): `Static` or `Moving`, which advances the
cylinders of `info["nav"].layout` at the start of every step, so the physics, the outcome and the
scans of that step see them moved; domain randomization (`EnvConfig.randomization`,
`randomize.stage`): `randomize.Nominal` (off: every method the identity, no state, the nominal
program) or a `randomize.Perturbation` per episode and its processes in `NavInfo.randomization`.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
from brax.envs.base import Env, State
from flax import struct

from mjxnav.config import EnvConfig
from mjxnav.sim import arena, lidar, motion, safety
from mjxnav.sim.quadrotor import Quadrotor
from mjxnav.sim.rotations import quat_yaw
from mjxnav.task import autoreset, curriculum, observation, randomize, rewards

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
                 velocity: jax.Array, nav: NavInfo) -> StepOutcome:
    """Goal events, collision and time-limit tests and the reward of the step that left the
    vehicle at `position`, `velocity` (3,) world frame, in the episode `nav` describes before
    the step (its prev_dist, prev_velocity, inside, reached, step and reward_weights).
    `NavEnv.step` runs exactly this."""
    xy, velocity_xy = position[:2], velocity[:2]
    dist = jnp.linalg.norm(layout.goal - xy)
    shaping_dist = shaping_distance(config, layout, xy)
    inside = dist < config.goal_radius_m
    entered_first = inside & ~nav.reached
    left = ~inside & nav.inside & nav.reached
    reached = nav.reached | inside
    step = nav.step + 1
    clearance = footprint_clearance(config, layout, xy)
    weights = nav.reward_weights
    clearance_ahead = footprint_clearance(config, layout,
                                          xy + velocity_xy * weights["clear_lookahead_s"])
    collided = collision(config, layout, position, velocity, clearance)
    truncated = (step >= config.episode_steps) & ~collided
    done = collided | truncated

    terms = rewards.reward_terms(
        config.reward, prev_dist_m=nav.prev_dist, dist_m=shaping_dist,
        velocity_xy=velocity_xy, prev_velocity_xy=nav.prev_velocity,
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
    stage = randomize.stage(config.randomization)
    if stage.enabled and perturbation is None:
        raise ValueError("with env.randomization on, the scan needs the episode's perturbation")
    state = () if not stage.enabled else randomize.Episode(perturbation=perturbation,
                                                           processes=None)
    return _scan_with(stage, state, config, layout, position, quat, key)


def _scan_with(stage, state, config: EnvConfig, layout: arena.Layout, position: jax.Array,
               quat: jax.Array, key: jax.Array | None) -> jax.Array:
    # The barrier keeps XLA from constant-folding scans of fixed layouts (the walls of the
    # 6x6 arena, say) at compile time: slow to fold, and nothing to gain at run time.
    layout = jax.lax.optimization_barrier(layout)
    return stage.scan(state, layout, position, quat, quat_yaw(quat), key, config.lidar)


@struct.dataclass
class NavInfo:
    """NavEnv's own state of one episode, kept in `state.info["nav"]` (typed, one field each).

    Beside it `state.info` holds the keys a learner reads from any auto-resetting env:
    "truncation", "final_obs", "privileged" and "final_privileged" (see the module doc), and
    whatever a wrapper adds."""

    rng: jax.Array  # (2,) uint32, the key of the next step
    layout: arena.Layout  # the episode's obstacles, start and goal
    ctrl: Any  # sim.control.ControllerState of the cascade
    step: jax.Array  # () int32, steps of the episode so far
    prev_action: jax.Array  # (2,) the last action, clipped (zero after a reset)
    prev_xy: jax.Array  # (2,) m, position at the end of the last step
    prev_velocity: jax.Array  # (2,) m/s, velocity at the end of the last step
    prev_dist: jax.Array  # () m, `shaping_distance` at the end of the last step
    inside: jax.Array  # () bool, inside the goal radius
    reached: jax.Array  # () bool, the goal was reached this episode
    first_reach_step: jax.Array  # () int32, the step of the first reach, -1 before
    episode_return: jax.Array  # () the episode's reward so far
    path_length: jax.Array  # () m flown so far
    speed_sum: jax.Array  # () m/s, sum of the speeds per step
    utilization_sum: jax.Array  # () sum of the scans' LiDAR utilization
    min_clearance: jax.Array  # () m, least footprint clearance so far
    final_position: jax.Array  # (3,) m, the vehicle at the end of the last step, before a reset
    final_velocity: jax.Array  # (3,) m/s, likewise
    final_yaw: jax.Array  # () rad, likewise
    reward_weights: dict  # rewards.WEIGHTS -> () weight; set at reset, kept across auto-resets
    randomization: Any  # randomize.Episode with randomization on, () when off
    scan_history: jax.Array  # (frames, sectors) m of the scan memory; (0, 0) when off
    curriculum: Any  # curriculum.Levels (the layout buffer) with it on, () when off
    spare: Any  # autoreset.Spare (the next episode) with layout_draw "rollout", () with "step"


def nav_info(state: State) -> NavInfo:
    """NavEnv's typed episode state of a `State` (its `info["nav"]`)."""
    return state.info["nav"]


class NavEnv(Env):
    """Mapless LiDAR navigation of a quadrotor to a goal (see the module docstring)."""

    def __init__(self, config: EnvConfig | None = None, moving: bool | None = None):
        """`moving` picks the obstacle motion stage (`mjxnav.sim.motion.stage`): None follows
        the config's scenario (moving if it names one with moving cylinders)."""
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
        self.randomization = randomize.stage(cfg.randomization)
        """Domain randomization, chosen at build time: `randomize.Nominal` (every stage the
        identity: the nominal program) or `randomize.Randomized`."""
        self.curriculum = curriculum.stage(cfg.curriculum)
        """The layouts' curriculum, chosen at build time: `curriculum.Fresh` (every layout
        fresh) or `curriculum.Replay` (prioritized level replay)."""
        self.draw = autoreset.stage(cfg)
        """When auto-resets' layouts are drawn: `autoreset.EveryStep` or `autoreset.PerRollout`."""
        self.motion = motion.stage(cfg, moving)
        """The obstacle motion, chosen at build time: `motion.Static` (the identity) or
        `motion.Moving` (cylinders advanced at the start of every step)."""
        self._memory = (self.obs_layout.field("scan_memory") if cfg.scan_memory_frames
                        else observation.NoMemory())
        """The observation's `ScanMemory` field, or `NoMemory` (the paper's observation)."""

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
        state = self.reset_to(self._sample_layout(k_layout), k_episode)
        if not self.curriculum.enabled:
            return state
        nav = nav_info(state).replace(curriculum=self.curriculum.start(k_layout, True))
        return state.replace(info={**state.info, "nav": nav})

    def reset_to(self, layout: arena.Layout, rng: jax.Array,
                 perturbation: randomize.Perturbation | None = None) -> State:
        """A new episode in the given layout (evaluation uses this for held-out layouts).
        `perturbation` fixes this episode's perturbation instead of drawing it from
        `EnvConfig.randomization`, which must be on (later episodes draw)."""
        k_scan, k_next = jax.random.split(rng)
        phys, kin, nav = self._begin(layout, k_next, rewards.weights_of(self.config.reward),
                                     perturbation)
        # A given layout is no key's: its episode never enters the curriculum's buffer.
        levels = self.curriculum.start(k_next, False)
        nav = nav.replace(curriculum=levels, spare=self.draw.start(self._sample_layout,
                                                                   self.curriculum, levels, rng))
        ranges = self._scan(layout, kin, k_scan, nav)
        nav, memory = self._remember(nav, ranges, jnp.bool_(True))
        obs = self._observe(layout, kin, nav.prev_action, ranges, nav, memory)
        nav, obs = self._delay_observation(nav, obs, jnp.bool_(True))
        privileged = self._privileged(layout, kin, nav.step)
        f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        info = {"nav": nav, "truncation": f32(0.0), "final_obs": obs, "privileged": privileged,
                "final_privileged": privileged}
        metrics = {f"reward/{t}": f32(0.0) for t in rewards.TERMS}
        metrics["episode/done"] = f32(0.0)
        metrics.update({f"episode/{m}": f32(0.0) for m in EPISODE_METRICS})
        metrics.update(self.curriculum.metrics(nav.curriculum))
        metrics.update(self.draw.metrics(False))
        return State(pipeline_state=phys, obs=obs, reward=f32(0.0), done=f32(0.0),
                     metrics=metrics, info=info)

    def step(self, state: State, action: jax.Array) -> State:
        """One 0.02 s control period under the velocity command `action` (see module doc)."""
        cfg = self.config
        if "first_obs" in state.info:
            raise ValueError("NavEnv resets itself with a fresh layout; brax's AutoResetWrapper "
                             "would replay each environment's first one: train with "
                             "wrap_env_fn=mjxnav.brax_training_wrap (see mjxnav/deploy/brax_training.py)")
        nav = nav_info(state)
        # The obstacles move during the control period: physics, outcome and scans see them there.
        layout = self.motion.advance(nav.layout)
        k_layout, k_begin, k_scan, k_final, k_next = jax.random.split(nav.rng, 5)
        rz = self.randomization

        action = jnp.clip(jnp.nan_to_num(jnp.asarray(action, jnp.float32), nan=0.0), -1.0, 1.0)
        randomization, flown = rz.delay_action(nav.randomization, action)
        nav = nav.replace(randomization=randomization)
        command = self._command(state.pipeline_state, flown,
                                self._ranges_of(rz.last_sensed(nav.randomization, state.obs)))
        phys, ctrl = self.vehicle.control_period(
            state.pipeline_state, nav.ctrl, command, self.physics_model(layout),
            rz.disturbance(nav.randomization, self.vehicle.params.mass_kg))
        kin = self.vehicle.kinematics(phys)

        xy, velocity = kin.position[:2], kin.velocity[:2]
        out = step_outcome(cfg, layout, kin.position, kin.velocity, nav)
        (shaping_dist, inside, entered_first, _, reached, step, clearance, collided, truncated,
         done, terms, reward) = out

        first_reach = jnp.where(entered_first & (nav.first_reach_step < 0), step,
                                nav.first_reach_step)
        stepped = nav.replace(
            layout=layout,
            ctrl=ctrl,
            step=step,
            prev_action=action,
            prev_xy=jnp.nan_to_num(xy),
            prev_velocity=jnp.nan_to_num(velocity),
            prev_dist=jnp.nan_to_num(shaping_dist),
            inside=inside,
            reached=reached,
            first_reach_step=first_reach,
            episode_return=nav.episode_return + reward,
            path_length=nav.path_length + jnp.nan_to_num(jnp.linalg.norm(xy - nav.prev_xy)),
            speed_sum=nav.speed_sum + jnp.nan_to_num(jnp.linalg.norm(velocity)),
            min_clearance=jnp.minimum(nav.min_clearance, clearance),
            randomization=rz.advance(k_next, nav.randomization, cfg.control_period_s),
        )

        # Auto-reset with a new layout, start and goal, computed for every environment and
        # selected where done, so the traced step stays branch-free under vmap; one LiDAR scan
        # serves the continuing episodes and the new ones alike; the reward weights are kept.
        # The layout is drawn now or is the spare (`autoreset.stage`); the curriculum records
        # the ended episode and picks the next layout's key: fresh or a replayed one.
        levels, spare, new_layout, reused = self.draw.next_layout(
            self._sample_layout, self.curriculum, nav.curriculum, nav.spare, k_layout, done,
            truncated & inside)
        fresh_phys, fresh_kin, fresh = self._begin(new_layout, k_begin, nav.reward_weights,
                                                   curriculum=levels, spare=spare)
        pick = lambda new, old: jax.tree_util.tree_map(  # noqa: E731
            lambda a, b: jnp.where(done, a, b), new, old)
        next_nav = pick(fresh, stepped.replace(spare=spare))
        next_kin = pick(fresh_kin, kin)
        ranges = self._scan(next_nav.layout, next_kin, k_scan, next_nav)
        next_nav, memory = self._remember(next_nav, ranges, next_nav.step == 0)
        obs = self._observe(next_nav.layout, next_kin, next_nav.prev_action, ranges, next_nav,
                            memory)
        next_nav, obs = self._delay_observation(next_nav, obs, next_nav.step == 0)

        # The ended episode's last observation, for bootstrapping truncations: its LiDAR part is
        # the previous step's scan (the vehicle moved <= 8.5 cm since), or with exact_final_obs a rescan.
        if cfg.exact_final_obs:
            final_ranges = self._scan(layout, kin, k_final, stepped)
        else:
            last = rz.last_sensed(nav_info(state).randomization, state.obs)
            final_ranges = jnp.where(done, self._ranges_of(last), ranges)
        _, ended_memory = self._remember(stepped, final_ranges, False)
        _, ended_obs = self._delay_observation(
            stepped, self._observe(layout, kin, action, final_ranges, stepped, ended_memory), False)
        final_obs = jnp.where(done, ended_obs, obs)

        utilization = nav.utilization_sum + lidar.utilization(final_ranges, cfg.lidar)
        privileged = self._privileged(next_nav.layout, next_kin, next_nav.step)
        next_nav = next_nav.replace(
            utilization_sum=jnp.where(done, 0.0, utilization),
            rng=k_next,
            final_position=jnp.nan_to_num(kin.position),
            final_velocity=jnp.nan_to_num(kin.velocity),
            final_yaw=jnp.nan_to_num(self._heading(kin)),
        )
        # Keys a wrapper added to info (brax's EpisodeWrapper, say) pass through unchanged.
        info = {**state.info, "nav": next_nav, "truncation": truncated.astype(jnp.float32),
                "final_obs": final_obs, "privileged": privileged,
                "final_privileged": jnp.where(done, self._privileged(layout, kin, step),
                                              privileged)}

        steps_f = step.astype(jnp.float32)
        # Metrics a wrapper added (brax's EvalWrapper: "reward") keep their place in the
        # pytree, so a scan over steps sees the same structure; the wrapper updates them.
        metrics = {**state.metrics, **{f"reward/{t}": v for t, v in terms.items()}}
        metrics.update({
            "episode/done": done.astype(jnp.float32),
            "episode/return": stepped.episode_return,
            "episode/length": steps_f,
            "episode/success": (truncated & inside).astype(jnp.float32),
            "episode/collision": collided.astype(jnp.float32),
            "episode/timeout": (truncated & ~inside).astype(jnp.float32),
            "episode/reached": reached.astype(jnp.float32),
            "episode/time_to_goal_s": jnp.maximum(first_reach, 0).astype(jnp.float32)
            * cfg.control_period_s,
            "episode/path_length_m": stepped.path_length,
            "episode/mean_speed_mps": stepped.speed_sum / steps_f,
            "episode/lidar_utilization": utilization / steps_f,
            "episode/min_clearance_m": stepped.min_clearance,
        })
        metrics.update(self.curriculum.metrics(levels))
        metrics.update(self.draw.metrics(reused))
        return state.replace(
            pipeline_state=self.vehicle.select(done, fresh_phys, phys),
            obs=obs,
            reward=reward,
            done=done.astype(jnp.float32),
            metrics=metrics,
            info=info,
        )

    def refresh(self, state: State, key: jax.Array) -> State:
        """`state` with its spare episode drawn anew from `key` (2,) (`EnvConfig.layout_draw`
        "rollout": `mjxnav.task.autoreset`; one env, vmap it); unchanged under "step"."""
        nav = nav_info(state)
        spare = self.draw.draw(self._sample_layout, self.curriculum, nav.curriculum, key)
        return state.replace(info={**state.info, "nav": nav.replace(spare=spare)})

    def physics_model(self, layout: arena.Layout):
        """The mjx.Model an environment in `layout` steps its vehicle on: the shared model with
        the layout's obstacles written into its geoms (backend "mjx"), or None (rigid, or a
        trimmed MJX model without the arena, `EnvConfig.mjx_trim`)."""
        if self.config.backend != "mjx" or not self.vehicle.arena_in_model:
            return None
        return arena.write_geoms(self.vehicle.mjx_model, layout, self.geom_ids,
                                 self.config.arena)

    def _begin(self, layout: arena.Layout, rng: jax.Array, reward_weights: dict,
               perturbation: randomize.Perturbation | None = None, curriculum=(), spare=()):
        """Physics state, kinematics and `NavInfo` (carrying `curriculum` and `spare`) of a new
        episode in `layout`, before any scan; the perturbation is `perturbation` or drawn."""
        cfg = self.config
        start = jnp.concatenate([layout.start, jnp.array([cfg.control.flight_height_m])])
        randomization, yaw_offset, velocity = self.randomization.begin(
            rng, self.obs_layout.sensed_size, perturbation)
        phys, ctrl = self.vehicle.init(start, layout.start_yaw + yaw_offset, velocity)
        kin = self.vehicle.kinematics(phys)
        dist = jnp.linalg.norm(layout.goal - kin.position[:2])
        inside = dist < cfg.goal_radius_m
        f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        nav = NavInfo(
            rng=rng,
            layout=layout,
            ctrl=ctrl,
            step=jnp.zeros((), jnp.int32),
            prev_action=jnp.zeros(2, jnp.float32),
            prev_xy=kin.position[:2],
            prev_velocity=kin.velocity[:2],
            prev_dist=shaping_distance(cfg, layout, kin.position[:2]),
            inside=inside,
            reached=inside,
            first_reach_step=jnp.where(inside, 0, -1).astype(jnp.int32),
            episode_return=f32(0.0),
            path_length=f32(0.0),
            speed_sum=f32(0.0),
            utilization_sum=f32(0.0),
            min_clearance=self._clearance(layout, kin),
            final_position=kin.position,
            final_velocity=kin.velocity,
            final_yaw=self._heading(kin),
            reward_weights=reward_weights,
            randomization=randomization,
            # Filled from the episode's first scan (`_remember`); (0, 0) without a memory.
            scan_history=self._memory.empty(jnp),
            curriculum=curriculum,
            spare=spare,
        )
        return phys, kin, nav

    # ------------------------------------------------------------------------- internals

    def _delay_observation(self, nav: NavInfo, obs: jax.Array, fresh) -> tuple[NavInfo, jax.Array]:
        """(nav, the observation the policy gets) under observation latency: the sensed part
        lags, the previous action is current. `fresh` marks an episode's first observation."""
        randomization, obs = self.randomization.delay_observation(
            nav.randomization, obs, fresh, self.obs_layout.sensed_size)
        return nav.replace(randomization=randomization), obs

    def _scan(self, layout, kin, key, nav: NavInfo):
        return _scan_with(self.randomization, nav.randomization, self.config, layout,
                          kin.position, kin.quat, key)

    def _clearance(self, layout, kin):
        """Distance between the footprint and the nearest obstacle (negative: overlapping)."""
        return footprint_clearance(self.config, layout, kin.position[:2])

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

    def _remember(self, nav: NavInfo, ranges, fresh):
        """(nav with this scan pushed into the scan memory's history, the remembered scans
        (frames * sectors,) m before it; None without a memory). `fresh` (an episode's first
        scan) starts the history from `ranges`."""
        m = self._memory
        history = jnp.where(fresh, m.start(ranges, jnp), nav.scan_history)
        return nav.replace(scan_history=m.push(history, ranges, jnp)), m.read(history)

    def _observe(self, layout, kin, prev_action, ranges, nav: NavInfo, memory=None):
        """The undelayed observation; with randomization on, of the state estimate. `memory`:
        the remembered scans (`_remember`), when the observation holds them."""
        position, velocity = self.randomization.estimate(nav.randomization, kin.position,
                                                         kin.velocity)
        values = {"goal": layout.goal - position[:2], "velocity": velocity[:2], "lidar": ranges,
                  "prev_action": prev_action}
        if memory is not None:
            values["scan_memory"] = memory
        return self.obs_layout.encode(values, jnp, heading_rad=self._heading(kin))
