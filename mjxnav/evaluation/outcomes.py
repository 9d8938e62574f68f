"""Per-trial records (`Rollout`) and failure classes: why a trial that did not succeed failed."""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from mjxnav.config import (
    EnvConfig,
)
from mjxnav.sim import arena, lidar, motion
from mjxnav.sim.rotations import wrap_angle


@struct.dataclass
class Rollout:
    """Trials of one scenario. N trials, T = episode_steps, B = LiDAR beams."""

    layouts: arena.Layout  # every leaf (N, ...)
    position: jax.Array  # (T, N, 3) m, vehicle position at the end of each step
    velocity: jax.Array  # (T, N, 3) m/s
    alive: jax.Array  # (T, N) bool, the step belongs to the trial's (first) episode
    ranges: jax.Array  # (T, B) m, LiDAR of trial 0 at the start of each step
    outcome: dict  # name -> (N,) per trial: the env's episode/* figures of its (first) episode,
    # plus max_speed_mps and ended (1.0 if the episode ended within episode_steps)
    yaw: Any = None  # (T, N) rad, the vehicle's heading at the end of each step; None (a
    # hand-built Rollout) reads as the layout's start heading throughout
    extras: Any = None  # the actor's per-step extras stacked, leaves (T, N, ...); None if it has none




# ------------------------------------------------------------------------ failure classes

FAILURE_CLASSES = (
    "collision_gap_end", "collision_wall", "collision_enclosure", "collision_cylinder",
    "collision_moving_head_on", "collision_moving_side", "collision_moving_rear",
    "collision_bounds", "timeout_gap_unseen", "timeout_before_gap", "timeout_after_gap",
    "timeout_no_gap", "reached_then_left",
)
"""Why a trial failed; `failure_classes` gives each failed trial exactly one of them.

- collision_gap_end: the nearest obstacle at the collision is the interior wall and the
  contact point (the nearest point of the wall's surface) is within `GAP_END_M` of one of the
  gap's two ends (the points (wall_x, gap_lo) and (wall_x, gap_hi) on the wall's center line);
- collision_wall: the interior wall elsewhere (or any wall slot beyond the generated ones);
- collision_enclosure: one of the four enclosure walls;
- collision_cylinder: the nearest obstacle is a static cylinder;
- collision_moving_head_on, collision_moving_side, collision_moving_rear: the nearest
  obstacle is a moving cylinder (`mjxnav.sim.motion`, at its place on the collision step),
  by the bearing of its center from the vehicle against the vehicle's direction of travel
  (its velocity, or its heading below `TRAVEL_MIN_SPEED_MPS`): within `HEAD_ON_DEG` it hit
  the cylinder head-on, beyond `REAR_DEG` the cylinder caught it from behind, between them
  from the side;
- collision_bounds: left the flight region (the open arena) or the altitude limits, or the
  state went non-finite; checked first, since then no obstacle need be near;
- timeout_gap_unseen: a timeout without a reach in which the gap was never seen (`gap_seen`);
- timeout_before_gap: a timeout, the gap seen but the goal side never reached;
- timeout_after_gap: a timeout after reaching the goal side of the interior wall: the
  vehicle's center more than half the wall's thickness beyond the wall's center line, on the
  goal's side (in the open arena, going around the wall counts too);
- timeout_no_gap: a timeout in a layout without an interior wall (Table 3's env1), where the
  three gap classes do not apply;
- reached_then_left: the goal radius was reached but the vehicle was outside it at the end
  (a timeout, whatever the gap).
"""

UNSEEN_NOTE = ("A collision is *unseen* when the obstacle's contact point lay outside the "
               "LiDAR's field of view at contact (in the rear blind sector), whatever its class.")

HEAD_ON_DEG = 45.0
"""A moving cylinder's contact within this bearing of the direction of travel is head-on."""
REAR_DEG = 135.0
"""... and beyond this bearing from it, from the rear (between the two: from the side)."""
TRAVEL_MIN_SPEED_MPS = 0.2
"""Below this speed the vehicle's direction of travel is its heading."""

SUCCESS_CLASS = -1
"""The class index `failure_classes` gives a trial that succeeded."""

GAP_END_M = 0.5
"""A collision with the interior wall whose contact point lies this close to a gap end (m) is
`collision_gap_end`: within about two vehicle radii, where a flight cuts the corner."""


def gap_seen(layout: arena.Layout, xy: jax.Array, yaw: jax.Array, lidar_config) -> jax.Array:
    """Whether the LiDAR at xy (2,) m with heading yaw (rad) sees the gap: the gap's center
    (wall_x, (gap_lo + gap_hi) / 2) lies within `range_m`, inside the field of view
    (|bearing - yaw| <= fov / 2, the rear blind sector excluded) and in the clear: an exact ray
    cast toward it (`lidar.ray_box` / `ray_circle`) meets no wall or cylinder before it. A beam
    of the real fan passes within half a beam spacing (0.65 deg) of that ray. False for
    layouts without a gap."""
    wall_x, lo, hi = layout.gap[0], layout.gap[1], layout.gap[2]
    center = jnp.stack([wall_x, (lo + hi) / 2])
    rel = center - xy
    dist = jnp.linalg.norm(rel)
    direction = rel / jnp.maximum(dist, 1e-9)
    bearing = jnp.arctan2(direction[1], direction[0]) - yaw
    bearing = wrap_angle(bearing)
    in_fov = jnp.abs(bearing) <= jnp.deg2rad(lidar_config.fov_deg) / 2
    t_wall = lidar.ray_box(xy[0], xy[1], direction[0], direction[1], layout.wall_center[:, 0],
                           layout.wall_center[:, 1], layout.wall_half[:, 0], layout.wall_half[:, 1],
                           layout.wall_yaw)
    t_cyl = lidar.ray_circle(xy[0], xy[1], direction[0], direction[1], layout.cyl_center[:, 0],
                             layout.cyl_center[:, 1], layout.cyl_radius)
    t_hit = jnp.minimum(jnp.min(jnp.where(layout.wall_valid, t_wall, jnp.inf)),
                        jnp.min(jnp.where(layout.cyl_valid, t_cyl, jnp.inf)))
    clear = t_hit >= dist - 1e-3
    return layout.has_gap & (dist <= lidar_config.range_m) & in_fov & clear


def _nearest_box_point(p, center, half, yaw):
    """Nearest point (2,) of an oriented 2-D box to p (2,) (p itself when inside)."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    d = p - center
    local = jnp.stack([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
    q = jnp.clip(local, -half, half)
    return center + jnp.stack([c * q[0] - s * q[1], s * q[0] + c * q[1]])


def _classify_one(layout, end_layout, position, velocity, yaw, alive, success, collision,
                  reached, env_config: EnvConfig, gap_end_m: float):
    """(class index, unseen) of one trial: `layout` at the start, `end_layout` on its last
    step (they differ where cylinders move), position and velocity (T, 3), yaw (T,), alive
    (T,), the rest scalars; unseen says the trial collided with the contact point outside the
    LiDAR's field of view (the bearing from the heading beyond fov / 2)."""
    cfg = env_config
    idx = {name: i for i, name in enumerate(FAILURE_CLASSES)}
    last = jnp.maximum(jnp.sum(alive) - 1, 0)
    end = position[last]
    xy = end[:2]
    bounds = (~arena.in_bounds(layout, xy) | (end[2] < cfg.min_altitude_m)
              | (end[2] > cfg.max_altitude_m))

    d_wall, d_cyl = arena.obstacle_distances(end_layout, xy)
    slot = jnp.argmin(d_wall)
    cylinder = jnp.min(d_cyl) < d_wall[slot]
    interior = jnp.isin(slot, jnp.array(arena.INTERIOR_WALL_SLOTS))
    enclosure = jnp.isin(slot, jnp.array(arena.ENCLOSURE_WALL_SLOTS))
    contact = _nearest_box_point(xy, layout.wall_center[slot], layout.wall_half[slot],
                                 layout.wall_yaw[slot])
    # The direction of the contact from the vehicle: toward the nearest cylinder's center, or the
    # nearest wall point (its center when the vehicle overlaps the wall, where that point is xy).
    c = jnp.argmin(d_cyl)
    to_wall = jnp.where(jnp.linalg.norm(contact - xy) > 1e-6, contact - xy,
                        layout.wall_center[slot] - xy)
    toward = jnp.where(cylinder, end_layout.cyl_center[c] - xy, to_wall)
    bearing = jnp.arctan2(toward[1], toward[0]) - yaw[last]
    bearing = wrap_angle(bearing)
    moving = cylinder & jnp.any(end_layout.cyl_velocity[c] != 0)
    v_xy = velocity[last, :2]
    travel = jnp.where(jnp.linalg.norm(v_xy) > TRAVEL_MIN_SPEED_MPS,
                       jnp.arctan2(v_xy[1], v_xy[0]), yaw[last])
    contact_deg = jnp.abs(jnp.rad2deg(wrap_angle(jnp.arctan2(toward[1], toward[0]) - travel)))
    moving_class = jnp.select([contact_deg <= HEAD_ON_DEG, contact_deg >= REAR_DEG],
                              [idx["collision_moving_head_on"], idx["collision_moving_rear"]],
                              idx["collision_moving_side"])
    unseen = collision & ~bounds & (jnp.abs(bearing) > jnp.deg2rad(cfg.lidar.fov_deg) / 2)
    ends = jnp.stack([jnp.stack([layout.gap[0], layout.gap[1]]),
                      jnp.stack([layout.gap[0], layout.gap[2]])])
    near_end = layout.has_gap & (jnp.min(jnp.linalg.norm(contact - ends, axis=-1)) <= gap_end_m)

    side = jnp.sign(layout.goal[0] - layout.gap[0])
    beyond = (position[:, 0] - layout.gap[0]) * side > cfg.arena.wall_thickness_m / 2
    passed = jnp.any(beyond & alive)
    # Scans are taken where the previous step ended (the start for the first one).
    scan_xy = jnp.concatenate([layout.start[None], position[:-1, :2]], axis=0)
    scan_yaw = jnp.concatenate([yaw[:1], yaw[:-1]])
    seen = jax.vmap(lambda p, h: gap_seen(layout, p, h, cfg.lidar))(scan_xy, scan_yaw)
    seen = jnp.any(seen & alive)

    collision_class = jnp.select(
        [bounds, moving, cylinder, interior & near_end, interior, enclosure],
        [idx["collision_bounds"], moving_class, idx["collision_cylinder"], idx["collision_gap_end"],
         idx["collision_wall"], idx["collision_enclosure"]], idx["collision_wall"])
    timeout_class = jnp.select(
        [reached, ~layout.has_gap, passed, seen],
        [idx["reached_then_left"], idx["timeout_no_gap"], idx["timeout_after_gap"],
         idx["timeout_before_gap"]], idx["timeout_gap_unseen"])
    cls = jnp.where(success, SUCCESS_CLASS, jnp.where(collision, collision_class, timeout_class))
    return cls.astype(jnp.int32), unseen


@functools.partial(jax.jit, static_argnames=("env_config", "gap_end_m", "moving"))
def _classify(layouts, position, velocity, yaw, alive, success, collision, reached, env_config,
              gap_end_m, moving):
    # Where the cylinders were on each trial's last step: the motion is deterministic, so the
    # start layout advanced by the steps flown (the identity for static obstacles).
    stage = motion.stage(env_config, moving)
    end = jax.vmap(stage.advance_steps)(layouts, jnp.sum(alive, axis=0))
    return jax.vmap(_classify_one, in_axes=(0, 0, 1, 1, 1, 1, 0, 0, 0, None, None))(
        layouts, end, position, velocity, yaw, alive, success, collision, reached, env_config,
        gap_end_m)


def classify(rollout: Rollout, env_config: EnvConfig | None = None,
             gap_end_m: float = GAP_END_M, moving: bool | None = None
             ) -> tuple[jax.Array, jax.Array]:
    """(classes, unseen), each (N,): each trial's index into `FAILURE_CLASSES` (int32,
    `SUCCESS_CLASS` = -1 if it succeeded), and whether it collided with the contact point
    outside the LiDAR's field of view (bool; `UNSEEN_NOTE`). Jitted and vmapped over trials;
    reads the rollout's layouts, positions (the collision point is the last position of the
    trial's episode), headings (`Rollout.yaw`: the scans' for `gap_seen`, the last one for the
    contact's bearing; the layout's start heading when the Rollout has none), alive mask and
    outcome (success, collision, reached). `moving` (None: whether the layouts have moving
    cylinders) replays the obstacle motion to the collision step."""
    o = rollout.outcome
    position = jnp.asarray(rollout.position)
    yaw = (jnp.broadcast_to(jnp.asarray(rollout.layouts.start_yaw, jnp.float32), position.shape[:2])
           if rollout.yaw is None else jnp.asarray(rollout.yaw, jnp.float32))
    moving = motion.moves(rollout.layouts) if moving is None else bool(moving)
    return _classify(rollout.layouts, position, jnp.asarray(rollout.velocity), yaw,
                     jnp.asarray(rollout.alive), jnp.asarray(o["success"]) > 0,
                     jnp.asarray(o["collision"]) > 0, jnp.asarray(o["reached"]) > 0,
                     env_config or EnvConfig(), float(gap_end_m), moving)


def failure_classes(rollout: Rollout, env_config: EnvConfig | None = None,
                    gap_end_m: float = GAP_END_M) -> jax.Array:
    """(N,) int32: each trial's index into `FAILURE_CLASSES`, `SUCCESS_CLASS` (-1) if it
    succeeded (the first half of `classify`)."""
    return classify(rollout, env_config, gap_end_m)[0]
