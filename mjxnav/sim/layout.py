"""The `Layout` pytree and the geometric queries on it: the bottom of the arena code.

A `Layout` has a fixed shape (`ArenaConfig.max_walls` wall boxes, `max_cylinders` cylinders),
so every arena fits one compiled model; unused slots are marked invalid and parked far outside
every arena. Everything that reads the geometry reads these arrays: the LiDAR (`mjxnav.sim.lidar`),
the collision check (`distance_to_obstacles`), the shaping distance (`path_distance`), the
batched MJX model and the MJCF export (`mjxnav.arena`). The generators that draw layouts live
in `mjxnav.arena`, above this module and the LiDAR; this one imports nothing of mjxnav.

Coordinates: x forward (start side at -x, goal side at +x), y left, z up, metres.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

ENCLOSURE_WALL_SLOTS = (0, 1, 2, 3)
"""Wall slots of the enclosure (+y, -y, +x, -x sides) in generated layouts (see `_walls`)."""
INTERIOR_WALL_SLOTS = (4, 5)
"""Wall slots of the interior wall (below and above the gap) in generated layouts."""

PARK_XY_M = 1000.0
"""Unused geoms are parked at x, y >= this (and below the floor): far outside any arena."""

@struct.dataclass
class Layout:
    """One arena. Shapes: W = ArenaConfig.max_walls, C = ArenaConfig.max_cylinders."""

    wall_center: jax.Array  # (W, 2) m, box center in the world xy plane
    wall_half: jax.Array  # (W, 2) m, half-extents along the box's own x and y axes
    wall_yaw: jax.Array  # (W,) rad, rotation of the box about z
    wall_valid: jax.Array  # (W,) bool, False for parked slots
    cyl_center: jax.Array  # (C, 2) m
    cyl_radius: jax.Array  # (C,) m
    cyl_valid: jax.Array  # (C,) bool
    cyl_velocity: jax.Array  # (C, 2) m/s, zero for a static cylinder (`mjxnav.sim.motion`)
    start: jax.Array  # (2,) m, start position (the vehicle flies at the configured height)
    start_yaw: jax.Array  # () rad, initial heading (the controller holds it)
    goal: jax.Array  # (2,) m, center of the goal region
    bounds: jax.Array  # (2, 2) m, [[x_min, y_min], [x_max, y_max]] of the flight region
    gap: jax.Array  # (3,) m, interior wall x and the gap's y_low, y_high (for figures)
    has_gap: jax.Array  # () bool, whether the layout has an interior wall with a gap

    @property
    def num_walls(self) -> int:
        return self.wall_valid.shape[-1]

    @property
    def num_cylinders(self) -> int:
        return self.cyl_valid.shape[-1]


# ------------------------------------------------------------------------- geometric queries


def _box_sdf(p, center, half, yaw):
    """Signed distance from points p (..., 2) to a 2-D oriented box; negative inside."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    d = p - center
    local = jnp.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)
    q = jnp.abs(local) - half
    outside = jnp.linalg.norm(jnp.maximum(q, 0.0), axis=-1)
    inside = jnp.minimum(jnp.max(q, axis=-1), 0.0)
    return outside + inside


def obstacle_distances(layout: Layout, xy: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(walls (W,), cylinders (C,)): the signed distance (m) from the point xy (2,) to each
    wall's and each cylinder's surface, negative inside; +inf for invalid (parked) slots."""
    d_wall = jax.vmap(_box_sdf, in_axes=(None, 0, 0, 0))(xy, layout.wall_center, layout.wall_half,
                                                          layout.wall_yaw)
    d_cyl = jnp.linalg.norm(xy - layout.cyl_center, axis=-1) - layout.cyl_radius
    return (jnp.where(layout.wall_valid, d_wall, jnp.inf),
            jnp.where(layout.cyl_valid, d_cyl, jnp.inf))


def distance_to_obstacles(layout: Layout, xy: jax.Array) -> jax.Array:
    """Distance (m) from the point xy (2,) to the nearest wall or cylinder surface; negative
    inside one; +inf if the layout has none. Invalid slots are ignored."""
    d_wall, d_cyl = obstacle_distances(layout, xy)
    return jnp.minimum(jnp.min(d_wall), jnp.min(d_cyl))


def crossing_windows(layout: Layout, margin_m: float = 0.0):
    """Where the line of the interior wall (x = layout.gap[0]) can be crossed: (lo, hi, valid),
    each (3,), the y ranges of the gap and, in an arena without an enclosure, of the open space
    beyond the wall's two ends, each shrunk by `margin_m` (a window narrower than 2 margin_m
    shrinks to its midpoint)."""
    big = 1e4
    wall_lo = layout.wall_center[4, 1] - layout.wall_half[4, 1]
    wall_hi = layout.wall_center[5, 1] + layout.wall_half[5, 1]
    lo = jnp.stack([layout.gap[1] + margin_m, wall_hi + margin_m, -big])
    hi = jnp.stack([layout.gap[2] - margin_m, big, wall_lo - margin_m])
    mid = (lo + hi) / 2
    narrow = lo > hi
    lo, hi = jnp.where(narrow, mid, lo), jnp.where(narrow, mid, hi)
    open_ends = ~jnp.any(layout.wall_valid[:4]) & layout.wall_valid[4] & layout.wall_valid[5]
    valid = jnp.stack([jnp.asarray(True), open_ends, open_ends])
    return lo, hi, valid


def path_distance(layout: Layout, xy: jax.Array, margin_m: float = 0.0) -> jax.Array:
    """Length (m) of the shortest path from xy (2,) to the goal around the interior wall.

    The wall is taken as the line x = layout.gap[0] (its thickness ignored, an error of at most
    `ArenaConfig.wall_thickness_m`), crossable only through `crossing_windows` shrunk by
    `margin_m` (the vehicle's radius, say); cylinders are ignored. Start and goal on one side,
    or a layout without an interior wall: the straight-line distance. Otherwise the path is
    straight to the best crossing point and on to the goal; the path length is convex in the
    crossing point's y, so the best one is the straight line's crossing clipped to the window.
    Continuous in xy, so its differences make a potential-based shaping reward.
    """
    goal = layout.goal
    direct = jnp.linalg.norm(goal - xy)
    wall_x = layout.gap[0]
    crosses = layout.has_gap & ((xy[0] - wall_x) * (goal[0] - wall_x) < 0)
    lo, hi, valid = crossing_windows(layout, margin_m)
    dx = goal[0] - xy[0]
    t = (wall_x - xy[0]) / jnp.where(jnp.abs(dx) > 1e-9, dx, 1e-9)
    y_line = xy[1] + jnp.clip(t, 0.0, 1.0) * (goal[1] - xy[1])
    points = jnp.stack([jnp.full((3,), wall_x), jnp.clip(y_line, lo, hi)], axis=-1)  # (3, 2)
    via = jnp.linalg.norm(points - xy, axis=-1) + jnp.linalg.norm(goal - points, axis=-1)
    return jnp.where(crosses, jnp.min(jnp.where(valid, via, jnp.inf)), direct)


def in_bounds(layout: Layout, xy: jax.Array) -> jax.Array:
    """Whether xy (2,) lies inside the layout's flight region."""
    return jnp.all((xy >= layout.bounds[0]) & (xy <= layout.bounds[1]))
