"""Procedural walled arenas: scenario generators and MJCF export of `mjxnav.sim.layout.Layout`.

A `Layout` (defined in `mjxnav.sim.layout` with its distance queries, and re-exported here) has a
fixed shape (`ArenaConfig.max_walls` wall boxes, `max_cylinders` cylinders), so every arena
fits one compiled model. Unused slots are marked invalid and parked far below
the floor, outside every sensor's reach. The LiDAR (`mjxnav.sim.lidar`), the collision check
(`distance_to_obstacles`) and the batched MJX model (`write_geoms`) all read the same Layout
arrays: one source of truth for the geometry.

Coordinates: x forward (start side at -x, goal side at +x), y left, z up, metres. Walls are
boxes that stand on the floor and are `wall_height_m` tall; cylinders likewise.

Scenarios (`scenario(name, key)`; the names live in the registry `mjxnav.scenarios`, where
`register_scenario` adds new generators):
- `6x6`, `9x9`, `12x12`: square enclosures of that inner side centered at the origin, with the
  paper's interior wall at x = 1.0 and its opening at y = 0.5..2.0 (Figure 7);
- `open`: the same interior wall, `open_span_m` long, with no enclosure; the flight region is a
  square of side `open_bounds_m`;
- `random`: Figure 10's randomized environment: enclosure sides, interior-wall position, gap
  position and width, start, goal and 0..`random_num_cylinders` cylinders all drawn per key;
  `random-dense` draws the same with `random_num_cylinders`..`max_cylinders` cylinders (for
  training mixes such as "random:1,random-dense:1": more cylinders in the way);
- `env1`..`env4`: Table 3's test layouts exactly as printed. The paper flew them indoors and
  does not give the room, so we assume a 6 m x 6 m enclosure around them;
- `rooms-6`, `rooms-9`, `rooms-12`, `rooms-6-12` (test rooms of the wall-size study): `random`'s
  draws with no cylinders, a 1.5 m gap and each side in 6-7.5, 8.25-9.75, 10.5-12 or 6-12 m;
- `env1u`..`env4u`: Table 3's room with obstacles training never shows (free-standing, turned
  boxes; cylinders of radius 0.1-0.6 m), and `table3-unseen`, one of the four per key with
  start and goal jittered;
- `clutter`, `narrow` (issue 39's harder levels, generated in `mjxnav.sim.levels`): `random`'s
  room with 8-16 cylinders of varied radius and free-standing boxes; an S-bend through two
  interior walls with 0.7-1.0 m gaps.

With a key, the fixed arenas (6x6, 9x9, 12x12, open) draw start and goal at random on the two
sides of the interior wall; with `key=None` they use canonical positions (the middle of each
side, y = 0). `random` has no canonical layout: `key=None` gives the draw of `PRNGKey(0)`.
Table 3 layouts always use the table's positions.
"""

from __future__ import annotations

import functools
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjxnav import scenarios
from mjxnav.config import ArenaConfig, ConfigError, parse_arena_mix
from mjxnav.sim.layout import (  # noqa: F401 (re-exported: the layout type and its queries)
    ENCLOSURE_WALL_SLOTS,
    INTERIOR_WALL_SLOTS,
    PARK_XY_M,
    Layout,
    _box_sdf,
    crossing_windows,
    distance_to_obstacles,
    in_bounds,
    obstacle_distances,
    path_distance,
)
from mjxnav.sim.vehicle import ASSETS_DIR, VEHICLE_BODY, asset_path  # noqa: F401 (re-exported)

# ------------------------------------------------------------------------------- construction


def _parked_walls(cfg: ArenaConfig):
    w = cfg.max_walls
    center = jnp.stack([PARK_XY_M + 10.0 * jnp.arange(w), jnp.full((w,), PARK_XY_M)], axis=-1)
    return center, jnp.full((w, 2), 0.1), jnp.zeros((w,)), jnp.zeros((w,), bool)


def _parked_cylinders(cfg: ArenaConfig):
    c = cfg.max_cylinders
    center = jnp.stack([PARK_XY_M + 10.0 * jnp.arange(c), jnp.full((c,), -PARK_XY_M)], axis=-1)
    return center, jnp.full((c,), 0.1), jnp.zeros((c,), bool)


def _box(x0, x1, y0, y1):
    """Center and half-extents of the axis-aligned box [x0, x1] x [y0, y1]."""
    return jnp.stack([(x0 + x1) / 2, (y0 + y1) / 2]), jnp.stack([(x1 - x0) / 2, (y1 - y0) / 2])


def _walls(cfg: ArenaConfig, half_x, half_y, enclosed: bool, wall_x, gap_lo, gap_hi, span_y,
           has_wall=True):
    """Wall arrays for an enclosure of inner half-sides (half_x, half_y) and an interior wall.

    The enclosure's walls stand outside the inner region, so the free space is exactly
    2 half_x by 2 half_y. The interior wall at x = wall_x spans y in [-span_y, span_y] except
    the opening [gap_lo, gap_hi]; a zero-length segment is marked invalid.
    """
    t = cfg.wall_thickness_m
    # Slot order: ENCLOSURE_WALL_SLOTS, then INTERIOR_WALL_SLOTS (evaluation reads it).
    boxes = [
        _box(-half_x - t, half_x + t, half_y, half_y + t),  # +y side
        _box(-half_x - t, half_x + t, -half_y - t, -half_y),  # -y side
        _box(half_x, half_x + t, -half_y, half_y),  # +x side
        _box(-half_x - t, -half_x, -half_y, half_y),  # -x side
        _box(wall_x - t / 2, wall_x + t / 2, -span_y, gap_lo),  # interior, below the gap
        _box(wall_x - t / 2, wall_x + t / 2, gap_hi, span_y),  # interior, above the gap
    ]
    center0, half0, yaw0, valid0 = _parked_walls(cfg)
    center = center0.at[:6].set(jnp.stack([b[0] for b in boxes]))
    half = half0.at[:6].set(jnp.stack([b[1] for b in boxes]))
    valid = jnp.array([enclosed] * 4 + [True, True]) & (half[:6, 1] > 1e-6)
    valid = valid.at[4:].set(valid[4:] & has_wall)
    # Invalid slots keep parked coordinates so that nothing ever sees them.
    center = center.at[:6].set(jnp.where(valid[:, None], center[:6], center0[:6]))
    half = half.at[:6].set(jnp.where(valid[:, None], half[:6], half0[:6]))
    return center, half, yaw0, valid0.at[:6].set(valid)


def _sample_pair(key, cfg: ArenaConfig, start_box, goal_box):
    """Start and goal drawn uniformly in their boxes ((x0, x1, y0, y1) each), at least
    `min_start_goal_distance_m` apart when any of `placement_tries` candidates allows."""
    n = cfg.placement_tries
    ks, kg = jax.random.split(key)

    def draw(k, box):
        u = jax.random.uniform(k, (n, 2))
        lo = jnp.stack([box[0], box[2]])
        hi = jnp.stack([box[1], box[3]])
        return lo + u * jnp.maximum(hi - lo, 0.0)

    starts, goals = draw(ks, start_box), draw(kg, goal_box)
    dist = jnp.linalg.norm(starts - goals, axis=-1)
    ok = dist >= cfg.min_start_goal_distance_m
    # First acceptable candidate; if none is, the farthest pair.
    idx = jnp.where(ok.any(), jnp.argmax(ok), jnp.argmax(dist))
    return starts[idx], goals[idx]


def _sides(cfg: ArenaConfig, half_x, half_y, wall_x):
    """Start box (left of the interior wall) and goal box (right of it), shrunk by the margin."""
    m = cfg.vehicle_radius_m + cfg.clearance_m
    t = cfg.wall_thickness_m
    start_box = (-half_x + m, wall_x - t / 2 - m, -half_y + m, half_y - m)
    goal_box = (wall_x + t / 2 + m, half_x - m, -half_y + m, half_y - m)
    return start_box, goal_box


def _finish(cfg: ArenaConfig, walls, cylinders, start, goal, bounds, gap, has_gap,
            cyl_velocity=None) -> Layout:
    wc, wh, wy, wv = walls
    cc, cr, cv = cylinders
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    velocity = jnp.zeros((cfg.max_cylinders, 2)) if cyl_velocity is None else cyl_velocity
    return Layout(
        wall_center=f32(wc), wall_half=f32(wh), wall_yaw=f32(wy), wall_valid=jnp.asarray(wv, bool),
        cyl_center=f32(cc), cyl_radius=f32(cr), cyl_valid=jnp.asarray(cv, bool),
        cyl_velocity=f32(velocity),
        start=f32(start), start_yaw=jnp.zeros((), jnp.float32), goal=f32(goal),
        bounds=f32(bounds), gap=f32(gap), has_gap=jnp.asarray(has_gap, bool),
    )


def square_layout(cfg: ArenaConfig, key, side_m: float | None) -> Layout:
    """An enclosed square arena of inner side `side_m`, or the open arena for None (Figure 7)."""
    enclosed = side_m is not None
    half = (side_m if enclosed else cfg.open_span_m) / 2
    wall_x = cfg.interior_wall_x_m
    gap_lo, gap_hi = cfg.gap_y_m
    walls = _walls(cfg, half, half, enclosed, wall_x, gap_lo, gap_hi, half)
    start_box, goal_box = _sides(cfg, half, half, wall_x)
    if key is None:
        start = jnp.array([(start_box[0] + start_box[1]) / 2, 0.0])
        goal = jnp.array([(goal_box[0] + goal_box[1]) / 2, 0.0])
    else:
        start, goal = _sample_pair(key, cfg, start_box, goal_box)
    b = half if enclosed else cfg.open_bounds_m / 2
    bounds = jnp.array([[-b, -b], [b, b]])
    return _finish(cfg, walls, _parked_cylinders(cfg), start, goal, bounds,
                   jnp.array([wall_x, gap_lo, gap_hi]), True)


def _place_cylinders(key, cfg: ArenaConfig, half_x, half_y, wall_x, start, goal, count,
                     n_slots: int):
    """Up to `count` cylinders in the enclosure, sequentially, each at the first of
    `placement_tries` candidates that keeps clear of start, goal, the interior wall (so the
    gap stays open), the enclosure and the cylinders placed before; otherwise left empty.
    `n_slots` (static) is the most that `count` can be."""
    r = cfg.cylinder_radius_m
    rv = cfg.vehicle_radius_m
    passage = 2 * rv + 0.1  # a free corridor wider than the vehicle between any two obstacles
    c0, r0, v0 = _parked_cylinders(cfg)
    if n_slots == 0:
        return c0, r0, v0
    lo = jnp.stack([-half_x + r + passage, -half_y + r + passage])
    hi = jnp.stack([half_x - r - passage, half_y - r - passage])
    keys = jax.random.split(key, n_slots)

    def place(carry, inp):
        centers, valid = carry
        k, slot = inp
        cand = lo + jax.random.uniform(k, (cfg.placement_tries, 2)) * jnp.maximum(hi - lo, 0.0)
        clear = r + rv + cfg.clearance_m
        ok = jnp.linalg.norm(cand - start, axis=-1) >= clear
        ok &= jnp.linalg.norm(cand - goal, axis=-1) >= clear
        ok &= jnp.abs(cand[:, 0] - wall_x) >= r + cfg.wall_thickness_m / 2 + passage
        d_other = jnp.linalg.norm(cand[:, None, :] - centers[None, :, :], axis=-1)
        ok &= jnp.all((d_other >= 2 * r + passage) | ~valid[None, :], axis=-1)
        ok &= slot < count
        chosen = ok.any()
        centers = centers.at[slot].set(jnp.where(chosen, cand[jnp.argmax(ok)], centers[slot]))
        valid = valid.at[slot].set(chosen)
        return (centers, valid), None

    (centers, valid), _ = jax.lax.scan(place, (c0, v0), (keys, jnp.arange(n_slots)))
    radius = jnp.where(valid, r, r0)
    return centers, radius, valid


def random_layout(cfg: ArenaConfig, key, dense: bool = False) -> Layout:
    """Figure 10: random enclosure, interior wall and gap, start, goal and cylinders.

    0..`random_num_cylinders` cylinders; with `dense` (the "random-dense" scenario, for
    training mixes), `random_num_cylinders`..`max_cylinders` of them, all else drawn alike."""
    cylinders = ((cfg.random_num_cylinders, cfg.max_cylinders) if dense
                 else (0, cfg.random_num_cylinders))
    return _room(cfg, key, cfg.random_size_range_m, cfg.random_gap_width_range_m, cylinders)


ROOMS_GAP_WIDTH_M = 1.5
"""Gap width of the `rooms-*` test rooms: the middle of `random`'s 1-2 m, Table 3's width."""


def rooms_layout(cfg: ArenaConfig, key, side_range_m: tuple[float, float],
                 gap_width_m: float = ROOMS_GAP_WIDTH_M) -> Layout:
    """A test room of the wall-size study: `random`'s draws (each side of the enclosure
    uniform in `side_range_m`, independently; the interior wall's x, the gap's y, start and
    goal as `random` draws them) with no cylinders and a gap `gap_width_m` wide, so that
    success depends on the room's size and nothing else."""
    return _room(cfg, key, side_range_m, (gap_width_m, gap_width_m), (0, 0))


def _room(cfg: ArenaConfig, key, size_range_m, gap_width_range_m, cylinders: tuple[int, int]) -> Layout:
    """The randomized enclosure of `random_layout`: sides uniform in `size_range_m`, gap width
    uniform in `gap_width_range_m`, cylinders[0]..cylinders[1] cylinders (static bounds)."""
    if key is None:
        key = jax.random.PRNGKey(0)
    k_size, k_wall, k_gw, k_gy, k_pair, k_n, k_cyl = jax.random.split(key, 7)
    lo, hi = size_range_m
    half_x, half_y = jax.random.uniform(k_size, (2,), minval=lo / 2, maxval=hi / 2)
    t = cfg.wall_thickness_m
    reach = half_x - cfg.side_margin_m - t / 2
    wall_x = jax.random.uniform(k_wall, (), minval=-reach, maxval=reach)
    width = jax.random.uniform(k_gw, (), minval=gap_width_range_m[0], maxval=gap_width_range_m[1])
    gap_mid = jax.random.uniform(k_gy, (), minval=-half_y + width / 2, maxval=half_y - width / 2)
    gap_lo, gap_hi = gap_mid - width / 2, gap_mid + width / 2
    walls = _walls(cfg, half_x, half_y, True, wall_x, gap_lo, gap_hi, half_y)
    start_box, goal_box = _sides(cfg, half_x, half_y, wall_x)
    start, goal = _sample_pair(k_pair, cfg, start_box, goal_box)
    fewest, most = cylinders
    count = jax.random.randint(k_n, (), fewest, most + 1)
    cylinders = _place_cylinders(k_cyl, cfg, half_x, half_y, wall_x, start, goal, count, most)
    bounds = jnp.stack([jnp.stack([-half_x, -half_y]), jnp.stack([half_x, half_y])])
    return _finish(cfg, walls, cylinders, start, goal, bounds,
                   jnp.stack([wall_x, gap_lo, gap_hi]), True)


# Table 3 as printed: start, goal (r = 1.0), obstacles (r = 0.3), gap (wall x, y range).
TABLE3 = {
    "env1": dict(start=(-2.0, 0.0), goal=(2.0, 0.0), cylinders=((0.25, 0.0), (0.25, 0.6)), gap=None),
    "env2": dict(start=(-1.5, -1.0), goal=(2.5, 0.0), cylinders=(), gap=(0.5, -0.5, 1.0)),
    "env3": dict(start=(-1.5, 1.0), goal=(2.5, 0.0), cylinders=(), gap=(0.5, -0.5, 1.0)),
    "env4": dict(start=(-1.5, 1.0), goal=(2.0, 0.0), cylinders=(), gap=(0.25, -1.5, 0.0)),
}
TABLE3_ROOM_M = 6.0
"""Assumed side of the room around the Table 3 layouts (the paper flew them indoors)."""
TABLE3_CYLINDER_RADIUS_M = 0.3


def table3_layout(cfg: ArenaConfig, key, name: str) -> Layout:
    """Table 3's layout `name` (env1..env4) as printed; the key is ignored."""
    spec = TABLE3[name]
    half = TABLE3_ROOM_M / 2
    wall_x, gap_lo, gap_hi = spec["gap"] if spec["gap"] else (0.0, 0.0, 0.0)
    walls = _walls(cfg, half, half, True, wall_x, gap_lo, gap_hi, half, has_wall=spec["gap"] is not None)
    c0, r0, v0 = _parked_cylinders(cfg)
    n = len(spec["cylinders"])
    if n:
        c0 = c0.at[:n].set(jnp.array(spec["cylinders"]))
        r0 = r0.at[:n].set(TABLE3_CYLINDER_RADIUS_M)
        v0 = v0.at[:n].set(True)
    bounds = jnp.array([[-half, -half], [half, half]])
    return _finish(cfg, walls, (c0, r0, v0), jnp.array(spec["start"]), jnp.array(spec["goal"]),
                   bounds, jnp.array([wall_x, gap_lo, gap_hi]), spec["gap"] is not None)


# Table 3's room with obstacles that training never shows: free-standing boxes (training has
# only the enclosure and the interior wall, axis-aligned) and cylinder radii other than 0.3 m.
# Boxes are (x, y, half_x, half_y, yaw_deg), cylinders (x, y, radius), gaps as in TABLE3; every
# start and goal keeps clearance_m + TABLE3_UNSEEN_JITTER_M * sqrt(2) from every obstacle, and
# every passage the vehicle needs is at least 0.6 m wide (tests/test_arena.py checks both).
TABLE3_UNSEEN = {
    "env1u": dict(start=(-2.0, 0.0), goal=(2.0, 0.0), gap=None,
                  boxes=((0.25, 0.3, 0.3, 0.6, 0.0),), cylinders=((1.0, -1.0, 0.12),)),
    "env2u": dict(start=(-1.5, -1.0), goal=(2.0, 0.0), gap=(0.5, -0.5, 1.0),
                  boxes=((1.6, 1.6, 0.5, 0.15, 45.0),), cylinders=((-0.75, 0.15, 0.5),)),
    "env3u": dict(start=(-1.5, 1.0), goal=(2.0, 0.0), gap=(0.5, -0.5, 1.0),
                  boxes=((-1.0, -0.8, 0.6, 0.2, 30.0),), cylinders=((1.2, 0.6, 0.1),)),
    "env4u": dict(start=(-1.5, 1.0), goal=(2.0, 0.0), gap=(0.25, -1.5, 0.0),
                  boxes=((1.5, -1.5, 0.4, 0.4, 20.0),), cylinders=((-1.1, -0.7, 0.6),)),
}
TABLE3_UNSEEN_JITTER_M = 0.15
"""`table3-unseen` moves start and goal by up to this (m, uniform, per axis) in each draw."""


def table3_unseen_layout(cfg: ArenaConfig, key, name: str | None = None,
                         jitter_m: float = TABLE3_UNSEEN_JITTER_M) -> Layout:
    """Table 3's 6 m room with unseen obstacles (`TABLE3_UNSEEN`): `name` (env1u..env4u) gives
    that layout as listed (key ignored); None (the `table3-unseen` scenario) draws one of the
    four per key, uniformly, its start and goal each moved by up to +-`jitter_m` per axis.
    Needs 2 free wall slots (`max_walls` >= 8) and 1 cylinder slot."""
    if cfg.max_walls < 8 or cfg.max_cylinders < 1:
        raise ConfigError("the unseen Table 3 layouts need env.arena.max_walls >= 8 and "
                          f"max_cylinders >= 1 (got {cfg.max_walls}, {cfg.max_cylinders})")
    if name is not None:
        return _table3_unseen(cfg, name)
    k_pick, k_start, k_goal = jax.random.split(key, 3)
    layouts = [_table3_unseen(cfg, n) for n in TABLE3_UNSEEN]
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *layouts)
    pick = jax.random.randint(k_pick, (), 0, len(layouts))
    layout = jax.tree.map(lambda x: x[pick], stacked)
    shift = lambda k: jax.random.uniform(k, (2,), minval=-jitter_m, maxval=jitter_m)  # noqa: E731
    return layout.replace(start=layout.start + shift(k_start), goal=layout.goal + shift(k_goal))


def _table3_unseen(cfg: ArenaConfig, name: str) -> Layout:
    spec = TABLE3_UNSEEN[name]
    half = TABLE3_ROOM_M / 2
    wall_x, gap_lo, gap_hi = spec["gap"] if spec["gap"] else (0.0, 0.0, 0.0)
    wc, wh, wy, wv = _walls(cfg, half, half, True, wall_x, gap_lo, gap_hi, half,
                            has_wall=spec["gap"] is not None)
    for i, (x, y, hx, hy, yaw_deg) in enumerate(spec["boxes"], start=6):
        wc, wh = wc.at[i].set(jnp.array([x, y])), wh.at[i].set(jnp.array([hx, hy]))
        wy, wv = wy.at[i].set(math.radians(yaw_deg)), wv.at[i].set(True)
    c0, r0, v0 = _parked_cylinders(cfg)
    for i, (x, y, r) in enumerate(spec["cylinders"]):
        c0, r0, v0 = c0.at[i].set(jnp.array([x, y])), r0.at[i].set(r), v0.at[i].set(True)
    bounds = jnp.array([[-half, -half], [half, half]])
    return _finish(cfg, (wc, wh, wy, wv), (c0, r0, v0), jnp.array(spec["start"]),
                   jnp.array(spec["goal"]), bounds, jnp.array([wall_x, gap_lo, gap_hi]),
                   spec["gap"] is not None)


def scenario(name: str, key: jax.Array | None = None, config: ArenaConfig | None = None) -> Layout:
    """The Layout of a registered scenario (see the module docstring); jittable in `key`.

    Args:
      name: a name of `mjxnav.scenarios.names()`.
      key: PRNG key for the random draws; None gives the fixed arenas' canonical start and
        goal, and `random`'s draw of `PRNGKey(0)`.
      config: arena settings; defaults to `ArenaConfig()`.
    """
    cfg = config or ArenaConfig()
    if not scenarios.is_registered(name):
        raise ConfigError(f"scenario must be one of {', '.join(scenarios.names())} (got {name!r})")
    spec = scenarios.get(name)
    if spec.fixed:
        return spec.generate(cfg, None)
    return _generator(spec.generate, cfg)(key)


def turned(layout: Layout, angle_rad, center) -> Layout:
    """`layout` turned by `angle_rad` about `center` (2,) m, counter-clockwise: walls (their
    yaw too), cylinders, start heading and goal; the start is turned too (it stays put when it
    is the center). The flight region, an axis-aligned box, becomes the box around the turned
    one. `gap` keeps the unturned description (figures and failure classes read it as
    axis-aligned). Parked slots stay parked."""
    angle = jnp.asarray(angle_rad, jnp.float32)
    center = jnp.asarray(center, jnp.float32)
    c, s = jnp.cos(angle), jnp.sin(angle)
    rotation = jnp.stack([jnp.stack([c, s]), jnp.stack([-s, c])])
    turn = lambda p: center + (p - center) @ rotation  # noqa: E731
    lo, hi = layout.bounds[0], layout.bounds[1]
    corners = turn(jnp.stack([lo, hi, jnp.stack([lo[0], hi[1]]), jnp.stack([hi[0], lo[1]])]))
    return layout.replace(
        wall_center=jnp.where(layout.wall_valid[:, None], turn(layout.wall_center), layout.wall_center),
        wall_yaw=jnp.where(layout.wall_valid, layout.wall_yaw + angle, layout.wall_yaw),
        cyl_center=jnp.where(layout.cyl_valid[:, None], turn(layout.cyl_center), layout.cyl_center),
        cyl_velocity=layout.cyl_velocity @ rotation,
        start=turn(layout.start), start_yaw=layout.start_yaw + angle, goal=turn(layout.goal),
        bounds=jnp.stack([corners.min(axis=0), corners.max(axis=0)]))


@functools.lru_cache(maxsize=None)
def _generator(fn, cfg: ArenaConfig):
    """`key -> Layout` for a generated scenario; cached so that eager calls reuse one jit."""
    return jax.jit(lambda key: fn(cfg, key))


def sampler(spec: str, config: ArenaConfig | None = None):
    """A jittable `key -> Layout` drawing from a scenario or a weighted mix ("6x6:1,random:3")."""
    cfg = config or ArenaConfig()
    names, weights = parse_arena_mix(spec)
    if len(names) == 1:
        return lambda key: scenario(names[0], key, cfg)
    branches = [lambda k, n=n: scenario(n, k, cfg) for n in names]
    logits = jnp.log(jnp.asarray(weights))

    def draw(key):
        k_pick, k_layout = jax.random.split(key)
        return jax.lax.switch(jax.random.categorical(k_pick, logits), branches, k_layout)

    return draw


def empty_layout(config: ArenaConfig | None = None) -> Layout:
    """A layout with every slot parked: the template compiled into the training model."""
    cfg = config or ArenaConfig()
    z2 = jnp.zeros((2,))
    return _finish(cfg, _parked_walls(cfg), _parked_cylinders(cfg), z2, z2,
                   jnp.array([[-1.0, -1.0], [1.0, 1.0]]), jnp.zeros((3,)), False)


# ------------------------------------------------------------------------------- MJCF export

WALL_GEOM = "wall{}"
CYLINDER_GEOM = "cylinder{}"
CYLINDER_BODY = "cylinder{}_body"
"""Mocap body of a cylinder slot in an MJCF with moving obstacles (`to_mjcf(mocap=True)`)."""
OBSTACLE_GROUP = 0
"""Geom group of walls and cylinders (the vehicle's geoms use another group)."""


def obstacle_geom_names(config: ArenaConfig | None = None) -> list[str]:
    """Names of the obstacle geoms in slot order: walls first, then cylinders."""
    cfg = config or ArenaConfig()
    return [WALL_GEOM.format(i) for i in range(cfg.max_walls)] + [
        CYLINDER_GEOM.format(i) for i in range(cfg.max_cylinders)]


def geom_arrays(layout: Layout, config: ArenaConfig | None = None):
    """Obstacle geometry in MuJoCo's terms, slot order as `obstacle_geom_names`.

    Returns (pos (G, 3), size (G, 3), quat (G, 4)) with G = max_walls + max_cylinders: boxes
    take half-sizes, cylinders (radius, half-height, 0); parked slots sit below the floor.
    """
    cfg = config or ArenaConfig()
    h = cfg.wall_height_m / 2
    wall_z = jnp.where(layout.wall_valid, h, -10 * h)
    cyl_z = jnp.where(layout.cyl_valid, h, -10 * h)
    w_pos = jnp.concatenate([layout.wall_center, wall_z[:, None]], axis=-1)
    c_pos = jnp.concatenate([layout.cyl_center, cyl_z[:, None]], axis=-1)
    w_size = jnp.concatenate([layout.wall_half, jnp.full_like(wall_z[:, None], h)], axis=-1)
    c_size = jnp.stack([layout.cyl_radius, jnp.full_like(cyl_z, h), jnp.zeros_like(cyl_z)], -1)
    half_yaw = layout.wall_yaw / 2
    zeros = jnp.zeros_like(half_yaw)
    w_quat = jnp.stack([jnp.cos(half_yaw), zeros, zeros, jnp.sin(half_yaw)], axis=-1)
    c_quat = jnp.tile(jnp.array([1.0, 0.0, 0.0, 0.0]), (layout.num_cylinders, 1))
    return (jnp.concatenate([w_pos, c_pos]), jnp.concatenate([w_size, c_size]),
            jnp.concatenate([w_quat, c_quat]))


def obstacle_geom_ids(mj_model, config: ArenaConfig | None = None) -> np.ndarray:
    """Geom ids of the obstacle slots in a compiled model, looked up by name."""

    ids = [mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in obstacle_geom_names(config)]
    if min(ids) < 0:
        raise ValueError("the model lacks obstacle geoms: build it with arena.to_mjcf")
    return np.asarray(ids)


def write_geoms(model, layout: Layout, geom_ids, config: ArenaConfig | None = None):
    """A copy of an (mjx or numpy-backed) model with this layout's obstacles written into its
    geom_pos, geom_size and geom_quat. vmap it over layouts for a batched model."""
    pos, size, quat = geom_arrays(layout, config)
    return model.tree_replace({
        "geom_pos": model.geom_pos.at[geom_ids].set(pos),
        "geom_size": model.geom_size.at[geom_ids].set(size),
        "geom_quat": model.geom_quat.at[geom_ids].set(quat),
    })


def batched_model(model, layouts: Layout, geom_ids, config: ArenaConfig | None = None):
    """One mjx.Model carrying each environment's geometry (leading axis B of `layouts`), and
    the in_axes that vmap needs: axis 0 for geom_pos / geom_size / geom_quat, None elsewhere."""
    pos, size, quat = jax.vmap(lambda lay: geom_arrays(lay, config))(layouts)
    n = pos.shape[0]

    def stacked(field, value):
        return jnp.broadcast_to(field, (n, *field.shape)).at[:, geom_ids].set(value)

    batched = model.tree_replace({
        "geom_pos": stacked(model.geom_pos, pos),
        "geom_size": stacked(model.geom_size, size),
        "geom_quat": stacked(model.geom_quat, quat),
    })
    in_axes = jax.tree_util.tree_map(lambda _: None, model)
    in_axes = in_axes.tree_replace({"geom_pos": 0, "geom_size": 0, "geom_quat": 0})
    return batched, in_axes


def _fmt(values) -> str:
    return " ".join(f"{float(v):.9g}" for v in np.ravel(values))


def to_mjcf(layout: Layout, config: ArenaConfig | None = None, flight_height_m: float = 1.0,
            goal_radius_m: float = 1.0, vehicle_xml: str | Path | None = None,
            mocap: bool | None = None) -> str:
    """A complete, standalone MJCF of the vehicle at the start in this layout.

    With `mocap` (None: when a cylinder of the layout moves) each cylinder geom sits in a
    mocap body named `CYLINDER_BODY`, which `mjxnav.sim.motion.write_mocap` moves.

    It adds to the vehicle model (assets/quadrotor.xml) a floor, a light, one box geom per wall
    slot and one cylinder geom per cylinder slot (named as `obstacle_geom_names`, in group
    OBSTACLE_GROUP, parked below the floor when unused), materials, cameras and a goal marker
    site (sites do not stop rays). `mujoco.MjModel.from_xml_string` loads the result.
    """
    cfg = config or ArenaConfig()
    layout = jax.tree_util.tree_map(np.asarray, layout)
    if layout.wall_valid.ndim != 1:
        raise ValueError("to_mjcf takes one layout, not a batch")
    root = ET.parse(vehicle_xml or asset_path("quadrotor.xml")).getroot()
    asset = root.find("asset")
    if asset is None:
        asset = ET.Element("asset")
        root.insert(0, asset)
    ET.SubElement(asset, "texture", name="arena_grid", type="2d", builtin="checker", width="512",
                  height="512", rgb1="0.82 0.84 0.86", rgb2="0.72 0.74 0.77")
    ET.SubElement(asset, "material", name="arena_floor", texture="arena_grid", texrepeat="8 8",
                  reflectance="0.05")
    ET.SubElement(asset, "material", name="arena_wall", rgba="0.55 0.45 0.38 1")
    ET.SubElement(asset, "material", name="arena_cylinder", rgba="0.25 0.45 0.7 1")

    world = root.find("worldbody")
    body = world.find(f"body[@name='{VEHICLE_BODY}']")
    if body is None:
        raise ValueError(f"vehicle MJCF has no body named {VEHICLE_BODY!r}")
    yaw = float(layout.start_yaw)
    body.set("pos", _fmt([*layout.start, flight_height_m]))
    body.set("quat", _fmt([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]))

    extent = float(np.max(np.abs(layout.bounds))) + 5.0
    # Parked slots sit 1 km away; without an explicit statistic MuJoCo would size the scene
    # (and its cameras' clipping planes) to include them, and renders would come out black.
    statistic = root.find("statistic")
    if statistic is None:
        statistic = ET.Element("statistic")
        root.insert(0, statistic)
    statistic.set("extent", f"{extent:.6g}")
    statistic.set("center", _fmt([*np.mean(layout.bounds, axis=0), 1.0]))
    statics = [
        ET.Element("light", name="arena_sun", pos=_fmt([0, 0, 8]), dir="0 0 -1", directional="true",
                   diffuse="0.7 0.7 0.7"),
        ET.Element("geom", name="floor", type="plane", size=_fmt([extent, extent, 0.1]),
                   material="arena_floor", group="2", contype="0", conaffinity="0"),
        ET.Element("camera", name="top", pos=_fmt([*np.mean(layout.bounds, axis=0), 2 * extent]),
                   xyaxes="1 0 0 0 1 0"),
    ]
    pos, size, quat = (np.asarray(a) for a in geom_arrays(layout, cfg))
    names = obstacle_geom_names(cfg)
    if mocap is None:
        mocap = bool(np.any(layout.cyl_valid[:, None] & (layout.cyl_velocity != 0)))
    for i, name in enumerate(names):
        is_wall = i < cfg.max_walls
        geom = ET.Element(
            "geom", name=name, type="box" if is_wall else "cylinder", pos=_fmt(pos[i]),
            size=_fmt(size[i] if is_wall else size[i][:2]), quat=_fmt(quat[i]),
            material="arena_wall" if is_wall else "arena_cylinder", group=str(OBSTACLE_GROUP),
            contype="0", conaffinity="0")
        if mocap and not is_wall:  # a mocap body at the geom's place, the geom at its origin
            body = ET.Element("body", name=CYLINDER_BODY.format(i - cfg.max_walls),
                              mocap="true", pos=geom.attrib.pop("pos"))
            body.append(geom)
            geom = body
        statics.append(geom)
    statics.append(ET.Element("site", name="goal", type="cylinder", pos=_fmt([*layout.goal, 0.01]),
                              size=_fmt([goal_radius_m, 0.005]), rgba="0.2 0.8 0.3 0.35", group="2"))
    for k, element in enumerate(statics):
        world.insert(k, element)
    ET.indent(root)
    return ET.tostring(root, encoding="unicode")
