"""Reference planners for moving obstacles (issue 39's `dynamic` level), built on the two of
`mjxnav.evaluation.planners` and flown by the same harness (`python -m mjxnav.evaluate
--planner lidar-dynamic|privileged-dynamic`).

- `DynamicLidarPlanner` (observation only): the LiDAR planner on a *predicted* scan. It keeps
  the scan points of the last `frames` steps in a frame anchored at the goal (a scan point
  relative to the vehicle minus the observed goal offset: the observation alone gives it, and
  static surfaces stay put there). Each scan point (every `beam_stride`-th beam) takes the
  displacement from its nearest point `frames` steps earlier as its velocity, kept when it
  lies in [`min_speed_mps`, `max_speed_mps`] (slower: a static surface sampled at another
  place; faster: another surface). The moving points are swept forward along their velocity
  for up to `horizon_s` (`sweep_samples` places), binned back into the beams they fall in, and
  each beam reads the nearest of its own range and those: the scan the obstacles will leave in
  the way. `LidarPlanner` then decides on it with the footprint inflated by `margin_m`. Its
  memory is the LiDAR planner's plus the point history, carried in the rollout.
- `DynamicPrivilegedPlanner` (an upper bound: it knows the map and the obstacles' true
  positions and velocities, `info["nav"].layout`, every step). At reset it plans the
  privileged planner's cost-to-go on the static obstacles only (the moving cylinders removed).
  Every step it scores the pursuit headings as the privileged planner does, plus a velocity-
  obstacle cost from the true moving cylinders: a heading flown at `cruise_mps` whose closest
  approach to a cylinder (both moving straight on) within `horizon_s` comes nearer than the
  cylinder's radius + `vehicle_radius_m` + `avoid_margin_m` costs `avoid_cost` x (1 - half
  the time to that approach / horizon_s): sooner conflicts cost more. The straight run at the
  goal is taken only when it is free of such conflicts, and the speed limit near obstacles
  reads the clearance to all of them, moving ones included. When a cylinder would reach the
  vehicle within the horizon even if it hovered (at the goal, say, where the base planner
  slows down), it escapes at `cruise_mps` along the heading of least conflict and
  cost-to-go (`escape_field_weight`). This is replanning on the true
  positions every step, locally: the global field is not recomputed (a 160 x 160 Dijkstra per
  step would cost more than the flight).

Shapes as in `mjxnav.evaluation.planners`: the public methods take one environment (vmap it);
`init` / `act` are the batched `Actor` methods.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import struct

from mjxnav.config import EnvConfig
from mjxnav.evaluation import planners
from mjxnav.evaluation.planners import (
    BugState,
    FieldPlan,
    LidarPlanner,
    PrivilegedPlanner,
)
from mjxnav.sim import arena, lidar, motion
from mjxnav.sim.rotations import wrap_angle
from mjxnav.task import observation


@struct.dataclass
class TrackState:
    """The dynamic LiDAR planner's per-env memory."""

    bug: BugState  # the LiDAR planner's mode memory
    points: jax.Array  # (frames, P, 2) m, tracked scan points in the goal-anchored frame, oldest first
    hit: jax.Array  # (frames, P) bool, the point is a return (not a max-range miss)


@dataclasses.dataclass(frozen=True)
class DynamicLidarPlanner:
    """The LiDAR planner on a scan predicted from tracked scan points (module docstring)."""

    env_config: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    heading_rad: float = 0.0
    """The vehicle's heading, held by the controller (as `LidarPlanner.heading_rad`)."""
    margin_m: float = 0.2
    """`LidarPlanner.margin_m`, inflated from its 0.1 m: moving obstacles need more room."""
    frames: int = 5
    """Steps between the two scans whose points are matched (0.1 s at 50 Hz)."""
    beam_stride: int = 2
    """Track every this-th beam's point."""
    min_speed_mps: float = 0.15
    """Apparent point speeds below this are read as static."""
    max_speed_mps: float = 2.0
    """... and above this as another surface coming into view, not motion."""
    horizon_s: float = 0.8
    """How far ahead the moving points are swept."""
    sweep_samples: int = 4
    """Places along each moving point's sweep (at horizon_s k / sweep_samples, k = 1..)."""

    def __post_init__(self):
        if self.frames < 1 or self.sweep_samples < 1 or self.beam_stride < 1:
            raise ValueError("frames, sweep_samples and beam_stride must be >= 1 (got "
                             f"{self.frames}, {self.sweep_samples}, {self.beam_stride})")

    @property
    def source(self) -> str:
        return "planner:lidar-dynamic"

    def describe(self) -> dict:
        return {"name": "lidar-dynamic", **{f.name: getattr(self, f.name)
                                             for f in dataclasses.fields(self) if f.name != "env_config"}}

    @property
    def base(self) -> LidarPlanner:
        return LidarPlanner(env_config=self.env_config, heading_rad=self.heading_rad,
                            margin_m=self.margin_m)

    def _points(self, obs):
        """(scan points relative to the vehicle (B, 2), goal-anchored (B, 2), hit (B,), ranges
        (B,)) of one observation, all beams."""
        cfg = self.env_config
        obs_layout = observation.layout(cfg)
        ranges = obs_layout.decode(obs, "lidar")
        heading = self.heading_rad if obs_layout.frame == "world" else 0.0
        angle = heading + lidar.beam_angles(cfg.lidar)
        rel = ranges[:, None] * jnp.stack([jnp.cos(angle), jnp.sin(angle)], -1)
        anchored = rel - obs_layout.decode(obs, "goal")
        return rel, anchored, ranges < cfg.lidar.range_m * (1 - 1e-6), ranges

    def predicted_ranges(self, state: TrackState, obs) -> jax.Array:
        """(num_beams,) m: the scan with the moving points swept ahead (module docstring)."""
        cfg = self.env_config
        rel, anchored, hit, ranges = self._points(obs)
        s = self.beam_stride
        rel, anchored, hit = rel[::s], anchored[::s], hit[::s]
        old, old_hit = state.points[0], state.hit[0]
        d = anchored[:, None, :] - old[None, :, :]
        dist2 = jnp.where(old_hit[None, :], jnp.sum(d * d, axis=-1), jnp.inf)
        j = jnp.argmin(dist2, axis=-1)
        dt = self.frames * cfg.control_period_s
        velocity = (anchored - old[j]) / dt
        speed = jnp.linalg.norm(velocity, axis=-1)
        moving = hit & old_hit[j] & (speed >= self.min_speed_mps) & (speed <= self.max_speed_mps)
        times = self.horizon_s * jnp.arange(1, self.sweep_samples + 1) / self.sweep_samples
        ahead = rel[None] + times[:, None, None] * velocity[None]  # (S, P, 2)
        heading = self.heading_rad if observation.layout(cfg).frame == "world" else 0.0
        bearing = wrap_angle(jnp.arctan2(ahead[..., 1], ahead[..., 0]) - heading)
        fov = math.radians(cfg.lidar.fov_deg)
        n = cfg.lidar.num_beams
        beam = jnp.round((bearing + fov / 2) / (fov / max(n - 1, 1))).astype(jnp.int32)
        valid = moving[None] & (beam >= 0) & (beam < n)
        r_ahead = jnp.where(valid, jnp.linalg.norm(ahead, axis=-1), cfg.lidar.range_m)
        return ranges.at[jnp.clip(beam, 0, n - 1).ravel()].min(r_ahead.ravel())

    def decide(self, state: TrackState, obs) -> tuple[jax.Array, TrackState]:
        """(2,) action and the next state, for one env, from its observation."""
        obs_layout = observation.layout(self.env_config)
        predicted = self.predicted_ranges(state, obs)
        lidar_slice = obs_layout.slice("lidar")
        seen = obs.at[lidar_slice].set(obs_layout.field("lidar").encode(predicted))
        action, bug = self.base.decide(state.bug, seen)
        _, anchored, hit, _ = self._points(obs)
        s = self.beam_stride
        points = jnp.concatenate([state.points[1:], anchored[None, ::s]])
        hits = jnp.concatenate([state.hit[1:], hit[None, ::s]])
        return action, TrackState(bug=bug, points=points, hit=hits)

    # Actor interface (batched)
    def init(self, params, layouts, obs):
        bug = self.base.init(params, layouts, obs)
        _, anchored, hit, _ = jax.vmap(self._points)(obs)
        s = self.beam_stride
        tile = lambda x: jnp.repeat(x[:, None, ::s], self.frames, axis=1)
        return TrackState(bug=bug, points=tile(anchored), hit=tile(hit))

    def act(self, params, carry, obs, info, key):
        return jax.vmap(self.decide)(carry, obs)


@dataclasses.dataclass(frozen=True)
class DynamicPrivilegedPlanner:
    """The privileged planner with a velocity-obstacle cost from the true moving cylinders."""

    env_config: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    horizon_s: float = 1.2
    """How far ahead conflicts with moving cylinders count."""
    avoid_margin_m: float = 0.15
    """Extra room kept from a moving cylinder at the closest approach."""
    avoid_cost: float = 50.0
    """Cost (m of cost-to-go) of a heading that conflicts now; half of it at the horizon."""
    cruise_mps: float = 2.0
    """Speed of the heading the conflicts are predicted for (and the base planner's cruise)."""
    escape_field_weight: float = 0.5
    """An escape heading's cost-to-go counts this much beside its conflict cost."""

    @property
    def source(self) -> str:
        return "planner:privileged-dynamic"

    def describe(self) -> dict:
        return {"name": "privileged-dynamic", **{f.name: getattr(self, f.name)
                                                  for f in dataclasses.fields(self) if f.name != "env_config"}}

    @property
    def base(self) -> PrivilegedPlanner:
        return PrivilegedPlanner(env_config=self.env_config, cruise_mps=self.cruise_mps)

    def plan(self, layout: arena.Layout) -> FieldPlan:
        """The base planner's cost-to-go over the static obstacles (moving cylinders removed)."""
        static = layout.cyl_valid & ~jnp.any(layout.cyl_velocity != 0, axis=-1)
        return self.base.plan(layout.replace(cyl_valid=static))

    def conflict_cost(self, layout: arena.Layout, xy: jax.Array, dirs: jax.Array,
                      speed_mps: float | None = None) -> jax.Array:
        """(K,) velocity-obstacle cost of each unit heading dirs (K, 2) flown at `speed_mps`
        (default `cruise_mps`; 0: hovering) from xy (2,) m."""
        speed = self.cruise_mps if speed_mps is None else speed_mps
        moving = layout.cyl_valid & jnp.any(layout.cyl_velocity != 0, axis=-1)  # (C,)
        rel = layout.cyl_center - xy  # (C, 2)
        w = layout.cyl_velocity[None] - speed * dirs[:, None, :]  # (K, C, 2)
        t = -jnp.sum(rel[None] * w, axis=-1) / jnp.maximum(jnp.sum(w * w, axis=-1), 1e-9)
        t = jnp.clip(t, 0.0, self.horizon_s)
        closest = jnp.linalg.norm(rel[None] + w * t[..., None], axis=-1)  # (K, C)
        reach = layout.cyl_radius + self.env_config.arena.vehicle_radius_m + self.avoid_margin_m
        conflict = moving[None] & (closest < reach[None])
        cost = self.avoid_cost * (1 - 0.5 * t / self.horizon_s)
        return jnp.max(jnp.where(conflict, cost, 0.0), axis=-1)

    def command(self, plan: FieldPlan, layout: arena.Layout, xy, velocity) -> jax.Array:
        """(2,) action in [-1, 1] for one env, in `layout` as it is now (true positions)."""
        k = self.base.directions
        angles = jnp.arange(k) * (2 * jnp.pi / k)
        dirs = jnp.stack([jnp.cos(angles), jnp.sin(angles)], axis=-1)
        to_goal = layout.goal - xy
        goal_dir = to_goal / jnp.maximum(jnp.linalg.norm(to_goal), 1e-6)
        penalty = self.conflict_cost(layout, xy, dirs)
        action = self.base.command(plan, layout, xy, velocity, penalty=penalty,
                                   goal_penalty=self.conflict_cost(layout, xy, goal_dir[None])[0])
        # Threatened where it is (a cylinder will reach it within the horizon even if it
        # hovers, near the goal say, where the base planner is slow): escape at cruise speed
        # along the least-conflicting heading that the static field allows.
        threat = self.conflict_cost(layout, xy, dirs[:1], 0.0)[0] > 0
        far = planners.sample_field(plan.field, plan.origin, plan.cell_m,
                                    xy + self.base.lookahead_m * dirs)
        escape = dirs[jnp.argmin(penalty + jnp.where(far >= 0.5 * planners._BIG, 1e3, 0.0)
                                 + self.escape_field_weight * far)]
        escape_action = jnp.clip(escape * self.cruise_mps / self.env_config.max_speed_cmd_mps,
                                 -1.0, 1.0)
        return jnp.where(threat, escape_action, action)

    # Actor interface (batched)
    def init(self, params, layouts, obs):
        return jax.vmap(self.plan)(layouts)

    def act(self, params, carry, obs, info, key):
        nav = info["nav"]
        return jax.vmap(self.command)(carry, nav.layout, nav.prev_xy, nav.prev_velocity), carry


@dataclasses.dataclass(frozen=True)
class DynamicOraclePlanner:
    """Sampling model-predictive control with the full state and the exact obstacle model: it
    shows what can be flown on `dynamic` (a method that flies it, not a bound on the level).

    Every step it reads the cylinders' true positions and velocities and rolls them
    `horizon_steps` control periods ahead with the very motion the environment runs
    (`mjxnav.sim.motion.Moving`: bounces off the walls and each other included). It flies each
    of `headings` x 2 constant velocity commands (at `cruise_mps` and `slow_fraction` of it,
    clipped per axis to `EnvConfig.max_speed_cmd_mps` as the action is) plus hovering through a
    first-order model of the cascade's velocity response (time constant `tau_s`, from the
    vehicle's velocity now), placed every `sample_every` periods. A command whose path comes
    within `margin_m` of any obstacle (moving or not) or leaves the arena at its k-th of S places
    costs `collision_cost` x (1 - 0.5 k / S); the static cost-to-go
    (`DynamicPrivilegedPlanner.plan`) where its path ends is added. The cheapest is flown, and
    the choice is made again at the next step. experiments/results/levels/README.md gives the
    seeds its defaults were picked on."""

    env_config: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    headings: int = 24
    """Directions of the sampled commands (every 15 degrees)."""
    cruise_mps: float = 2.0
    """Speed of the fast commands."""
    slow_fraction: float = 0.4
    """Speed of the slow commands, as a fraction of cruise_mps."""
    horizon_steps: int = 60
    """Control periods predicted (1.2 s at 50 Hz)."""
    sample_every: int = 2
    """Control periods between the predicted places tested for clearance."""
    tau_s: float = 0.2
    """Time constant of the velocity response assumed for a command."""
    margin_m: float = 0.1
    """Clearance a predicted path must keep from every obstacle."""
    collision_cost: float = 100.0
    """Cost (m of cost-to-go) of a command whose path conflicts at its first place, falling
    linearly to about half at its last (class docstring)."""

    @property
    def source(self) -> str:
        return "planner:oracle-dynamic"

    def describe(self) -> dict:
        return {"name": "oracle-dynamic", **{f.name: getattr(self, f.name)
                                              for f in dataclasses.fields(self) if f.name != "env_config"}}

    def plan(self, layout: arena.Layout) -> FieldPlan:
        """The static cost-to-go (moving cylinders removed), as the privileged-dynamic planner's."""
        return DynamicPrivilegedPlanner(env_config=self.env_config).plan(layout)

    def candidates(self) -> jax.Array:
        """(K, 2) m/s: the commands tried, `headings` at each of the two speeds, then hovering."""
        angles = jnp.arange(self.headings) * (2 * jnp.pi / self.headings)
        dirs = jnp.stack([jnp.cos(angles), jnp.sin(angles)], axis=-1)
        limit = self.env_config.max_speed_cmd_mps
        return jnp.clip(jnp.concatenate([self.cruise_mps * dirs,
                                         self.slow_fraction * self.cruise_mps * dirs,
                                         jnp.zeros((1, 2))]), -limit, limit)

    def futures(self, layout: arena.Layout) -> jax.Array:
        """(S, C, 2) m: the cylinders' centers after every `sample_every`-th of the next
        `horizon_steps` control periods (`sample_every`, 2 `sample_every`, ... periods ahead)."""
        moving = motion.stage(self.env_config, moving=True)

        def body(lay, _):
            lay = moving.advance(lay)
            return lay, lay.cyl_center

        centers = jax.lax.scan(body, layout, None, self.horizon_steps)[1]
        return centers[self.sample_every - 1::self.sample_every]

    def costs(self, plan: FieldPlan, layout: arena.Layout, xy, velocity) -> jax.Array:
        """(K,) cost of each of `candidates()` for one env, from xy, velocity (2,) now."""
        cfg = self.env_config
        commands = self.candidates()  # (K, 2)
        centers = self.futures(layout)  # (S, C, 2)
        steps = centers.shape[0]
        t = (jnp.arange(steps) + 1.0) * self.sample_every * cfg.control_period_s  # (S,)
        decay = jnp.exp(-t / self.tau_s)[None, :, None]
        # p(t) = xy + c t + (v0 - c) tau (1 - e^(-t/tau)) under dv/dt = (c - v) / tau.
        paths = (xy + commands[:, None] * t[None, :, None]
                 + (velocity - commands)[:, None] * self.tau_s * (1.0 - decay))  # (K, S, 2)

        def clearance(center, p):  # the obstacles at one time, the K places then
            lay = layout.replace(cyl_center=center)
            d = jax.vmap(lambda q: arena.distance_to_obstacles(lay, q))(p)
            inside = jax.vmap(lambda q: arena.in_bounds(lay, q))(p)
            return jnp.where(inside, d - cfg.arena.vehicle_radius_m, -1.0)

        clear = jax.vmap(clearance, in_axes=(0, 1), out_axes=1)(centers, paths)  # (K, S)
        unsafe = clear < self.margin_m
        first = jnp.argmax(unsafe, axis=1)  # first unsafe sample (0 if none; masked below)
        conflict = jnp.where(jnp.any(unsafe, axis=1),
                             self.collision_cost * (1.0 - 0.5 * first / steps), 0.0)
        to_go = planners.sample_field(plan.field, plan.origin, plan.cell_m, paths[:, -1])
        return conflict + to_go

    def command(self, plan: FieldPlan, layout: arena.Layout, xy, velocity) -> jax.Array:
        """(2,) action in [-1, 1] for one env, in `layout` as it is now (true positions)."""
        best = self.candidates()[jnp.argmin(self.costs(plan, layout, xy, velocity))]
        return jnp.clip(best / self.env_config.max_speed_cmd_mps, -1.0, 1.0)

    # Actor interface (batched)
    def init(self, params, layouts, obs):
        return jax.vmap(self.plan)(layouts)

    def act(self, params, carry, obs, info, key):
        nav = info["nav"]
        return jax.vmap(self.command)(carry, nav.layout, nav.prev_xy, nav.prev_velocity), carry


PLANNERS = {**planners.PLANNERS, "lidar-dynamic": DynamicLidarPlanner,
            "privileged-dynamic": DynamicPrivilegedPlanner, "oracle-dynamic": DynamicOraclePlanner}
"""Every reference planner by its `--planner` name."""


def parse_overrides(name: str, specs, prefix: str = "") -> dict:
    """{field: value} of "FIELD=VALUE" specs for the planner `name`: FIELD one of its dataclass
    fields (not env_config), VALUE of the field's type: a whole number >= 1 for an int field,
    a finite number for a float field (>= 0 but for the heading). Raises a ValueError (one line)
    naming the option (`prefix`), the field and what is allowed."""
    if name not in PLANNERS:
        raise ValueError(f"planner must be one of {', '.join(PLANNERS)} (got {name!r})")
    kinds = {f.name: f.type for f in dataclasses.fields(PLANNERS[name]) if f.name != "env_config"}
    out = {}
    for spec in specs:
        field, sep, text = spec.partition("=")
        field = field.strip()
        if not sep or field not in kinds:
            raise ValueError(f"{prefix}must be FIELD=VALUE with FIELD a field of the {name} "
                             f"planner: {', '.join(kinds)} (got {spec!r})")
        whole = kinds[field] in (int, "int")
        try:
            value = int(text) if whole else float(text)
        except ValueError:
            value = None
        low = 1 if whole else (-math.inf if field == "heading_rad" else 0.0)
        if value is None or not math.isfinite(value) or value < low:
            kind = "a whole number >= 1" if whole else (
                "a finite number" if low < 0 else "a finite number >= 0")
            raise ValueError(f"{prefix}{field} must be {kind} (got {text!r})")
        out[field] = value
    return out


def make(name: str, env_config: EnvConfig | None = None, **overrides):
    """A planner of `PLANNERS` by name for an env config, fields overridden."""
    if name not in PLANNERS:
        raise ValueError(f"planner must be one of {', '.join(PLANNERS)} (got {name!r})")
    return PLANNERS[name](env_config=env_config or EnvConfig(), **overrides)
