"""Harder worlds (issue 39): the `clutter`, `narrow` and `dynamic` difficulty levels.

All three are pure, jittable generators `fn(config, key) -> Layout` with the fixed slot counts of
`ArenaConfig` (registered in `mjxnav.scenarios`, outside the default evaluation set). Each one
guarantees a path for the vehicle's footprint (radius `ArenaConfig.vehicle_radius_m`):

- `clutter_layout`: `random`'s room (enclosure, interior wall, gap, start and goal drawn alike)
  with free-standing, turned boxes in the wall slots past the room's six and cylinders of
  varied radius. Every obstacle is placed as the disc around it, clear of start and goal by
  `vehicle_radius_m + clearance_m`, and clear of the enclosure, the interior wall and every
  other obstacle by a passage wider than the vehicle (`passage_m`). The inflated obstacles are
  then disjoint islands that touch no wall, so the free space stays connected and the gap open.
- `narrow_layout`: an enclosure with two interior walls whose gaps (`narrow_gap_width_range_m`,
  0.7-1.0 m by default) sit on opposite sides of the room, so the path is an S-bend through a
  corridor. A gap is never narrower than `2 vehicle_radius_m + narrow_gap_margin_m`: with the
  default 0.25 m radius a 0.7 m gap leaves 0.1 m of play on each side of the footprint, tight
  but flyable; a larger radius widens the narrowest gaps instead of making them impassable.
- `dynamic_layout`: `random`'s room with 4-12 cylinders that move (`Layout.cyl_velocity`,
  moved every control step by `mjxnav.sim.motion`), placed at t = 0 as `clutter`'s discs
  (so a path exists then) and far enough from the start that none reaches it within
  `dynamic_start_clear_s`.

`Layout.gap` and `has_gap` describe the first interior wall only (slots 4 and 5);
`path_distance` (the shaping distance) and the failure classes therefore know only that wall.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mjxnav import scenarios
from mjxnav.config import ArenaConfig, ConfigError
from mjxnav.sim.arena import (
    _box,
    _finish,
    _parked_cylinders,
    _sample_pair,
    _sides,
    _walls,
    sampler,
)
from mjxnav.sim.layout import Layout

ROOM_WALL_SLOTS = 6
"""Wall slots a room with one interior wall takes (enclosure 0-3, interior wall 4-5)."""
PASSAGE_MARGIN_M = 0.1
"""A passage between two obstacles is at least the vehicle's width plus this (as in `random`)."""


def passage_m(cfg: ArenaConfig) -> float:
    """Least free width kept between any two obstacles of a clutter level."""
    return 2 * cfg.vehicle_radius_m + PASSAGE_MARGIN_M


def clutter_slots(cfg: ArenaConfig) -> tuple[int, int]:
    """(boxes, cylinders) a clutter layout can hold under `cfg` (static): `clutter_num_boxes`
    limited to the free wall slots, the top of `clutter_num_cylinders` to `max_cylinders`."""
    boxes = min(cfg.clutter_num_boxes, cfg.max_walls - ROOM_WALL_SLOTS)
    return max(boxes, 0), min(cfg.clutter_num_cylinders[1], cfg.max_cylinders)


def clutter_layout(cfg: ArenaConfig, key) -> Layout:
    """`random`'s room with `clutter_num_boxes` free-standing boxes and
    `clutter_num_cylinders` cylinders of radius in `clutter_cylinder_radius_range_m`.

    Counts are capped by the slots the config has (`clutter_slots`): the default
    `max_cylinders=8` gives 8 cylinders every draw; `max_cylinders >= 16` gives the full 8-16.
    A slot whose `clutter_placement_tries` candidates all break a clearance rule stays empty.
    """
    if key is None:
        key = jax.random.PRNGKey(0)
    k_room, k_n, k_obs = jax.random.split(key, 3)
    room = _random_room(cfg, k_room)
    n_box, n_cyl = clutter_slots(cfg)
    count = jax.random.randint(k_n, (), min(cfg.clutter_num_cylinders[0], n_cyl), n_cyl + 1)
    n = n_box + n_cyl
    k_r, k_h, k_yaw, k_pos = jax.random.split(k_obs, 4)
    radius = jax.random.uniform(k_r, (n,), minval=cfg.clutter_cylinder_radius_range_m[0],
                                maxval=cfg.clutter_cylinder_radius_range_m[1])
    half = jax.random.uniform(k_h, (n, 2), minval=cfg.clutter_box_half_range_m[0],
                              maxval=cfg.clutter_box_half_range_m[1])
    yaw = jax.random.uniform(k_yaw, (n,), minval=-jnp.pi, maxval=jnp.pi)
    is_box = jnp.arange(n) < n_box
    wanted = is_box | (jnp.arange(n) - n_box < count)
    # A box is placed as the disc around it.
    bound = jnp.where(is_box, jnp.linalg.norm(half, axis=-1), radius)
    centers, placed = _place_discs(cfg, k_pos, room, bound, wanted)

    wc, wh, wy, wv = room["walls"]
    box_slots = slice(ROOM_WALL_SLOTS, ROOM_WALL_SLOTS + n_box)
    wc = wc.at[box_slots].set(jnp.where(placed[:n_box, None], centers[:n_box], wc[box_slots]))
    wh = wh.at[box_slots].set(jnp.where(placed[:n_box, None], half[:n_box], wh[box_slots]))
    wy = wy.at[box_slots].set(jnp.where(placed[:n_box], yaw[:n_box], wy[box_slots]))
    wv = wv.at[box_slots].set(placed[:n_box])
    cc, cr, cv = _parked_cylinders(cfg)
    cc = cc.at[:n_cyl].set(jnp.where(placed[n_box:, None], centers[n_box:], cc[:n_cyl]))
    cr = cr.at[:n_cyl].set(jnp.where(placed[n_box:], radius[n_box:], cr[:n_cyl]))
    cv = cv.at[:n_cyl].set(placed[n_box:])
    return _finish(cfg, (wc, wh, wy, wv), (cc, cr, cv), room["start"], room["goal"],
                   room["bounds"], room["gap"], True)


def _random_room(cfg: ArenaConfig, key) -> dict:
    """`random`'s enclosure, interior wall, gap, start and goal (no obstacles)."""
    k_size, k_wall, k_gw, k_gy, k_pair = jax.random.split(key, 5)
    lo, hi = cfg.random_size_range_m
    half_x, half_y = jax.random.uniform(k_size, (2,), minval=lo / 2, maxval=hi / 2)
    t = cfg.wall_thickness_m
    reach = half_x - cfg.side_margin_m - t / 2
    wall_x = jax.random.uniform(k_wall, (), minval=-reach, maxval=reach)
    g_lo, g_hi = cfg.random_gap_width_range_m
    width = jax.random.uniform(k_gw, (), minval=g_lo, maxval=g_hi)
    gap_mid = jax.random.uniform(k_gy, (), minval=-half_y + width / 2, maxval=half_y - width / 2)
    gap_lo, gap_hi = gap_mid - width / 2, gap_mid + width / 2
    start_box, goal_box = _sides(cfg, half_x, half_y, wall_x)
    start, goal = _sample_pair(k_pair, cfg, start_box, goal_box)
    return dict(walls=_walls(cfg, half_x, half_y, True, wall_x, gap_lo, gap_hi, half_y),
                half=jnp.stack([half_x, half_y]), wall_x=wall_x, start=start, goal=goal,
                bounds=jnp.stack([jnp.stack([-half_x, -half_y]), jnp.stack([half_x, half_y])]),
                gap=jnp.stack([wall_x, gap_lo, gap_hi]))


def _place_discs(cfg: ArenaConfig, key, room: dict, radius, wanted, start_extra=0.0,
                 tries: int | None = None):
    """Centers (N, 2) and placed (N,) for discs of `radius` (N,), in order, each at the first
    of `clutter_placement_tries` candidates clear of start, goal, enclosure, interior wall and
    the discs placed before (see the module docstring); unwanted or unplaceable ones are not.
    `start_extra` (N,) m keeps each disc that much farther from the start; `tries` replaces
    `clutter_placement_tries`."""
    rv, gap = cfg.vehicle_radius_m, passage_m(cfg)
    half, wall_x = room["half"], room["wall_x"]
    tries = cfg.clutter_placement_tries if tries is None else tries
    n = radius.shape[0]

    def place(carry, inp):
        centers, placed = carry
        k, slot = inp
        r = radius[slot]
        lo, hi = -half + r + gap, half - r - gap
        cand = lo + jax.random.uniform(k, (tries, 2)) * jnp.maximum(hi - lo, 0.0)
        clear = r + rv + cfg.clearance_m
        ok = (jnp.linalg.norm(cand - room["start"], axis=-1)
              >= clear + jnp.broadcast_to(start_extra, (n,))[slot])
        ok &= jnp.linalg.norm(cand - room["goal"], axis=-1) >= clear
        ok &= jnp.abs(cand[:, 0] - wall_x) >= r + cfg.wall_thickness_m / 2 + gap
        apart = jnp.linalg.norm(cand[:, None, :] - centers[None, :, :], axis=-1)
        ok &= jnp.all((apart >= r + radius[None, :] + gap) | ~placed[None, :], axis=-1)
        ok &= wanted[slot] & jnp.all(hi > lo)
        chosen = ok.any()
        centers = centers.at[slot].set(jnp.where(chosen, cand[jnp.argmax(ok)], centers[slot]))
        return (centers, placed.at[slot].set(chosen)), None

    init = (jnp.zeros((n, 2)), jnp.zeros((n,), bool))
    (centers, placed), _ = jax.lax.scan(place, init, (jax.random.split(key, n), jnp.arange(n)))
    return centers, placed


def narrow_gap_width(cfg: ArenaConfig, drawn):
    """A drawn gap width, never under the vehicle's width plus `narrow_gap_margin_m`."""
    return jnp.maximum(drawn, 2 * cfg.vehicle_radius_m + cfg.narrow_gap_margin_m)


def narrow_layout(cfg: ArenaConfig, key) -> Layout:
    """An S-bend: an enclosure with sides in `narrow_size_range_m`, two interior walls
    `narrow_corridor_range_m` apart (slots 4-5 and 6-7, so `max_walls >= 8`) whose gaps, each
    `narrow_gap_width` wide, open on opposite halves of the room at least
    `narrow_gap_offset_m` apart (centre to centre); start left of the first wall, goal right
    of the second, as `random` draws them. No cylinders."""
    if cfg.max_walls < ROOM_WALL_SLOTS + 2:
        raise ConfigError(f"the narrow level needs env.arena.max_walls >= {ROOM_WALL_SLOTS + 2} "
                          f"(got {cfg.max_walls})")
    if key is None:
        key = jax.random.PRNGKey(0)
    k_size, k_wall, k_corr, k_w, k_y, k_side, k_pair = jax.random.split(key, 7)
    lo, hi = cfg.narrow_size_range_m
    half_x, half_y = jax.random.uniform(k_size, (2,), minval=lo / 2, maxval=hi / 2)
    t = cfg.wall_thickness_m
    corridor = jax.random.uniform(k_corr, (), minval=cfg.narrow_corridor_range_m[0],
                                  maxval=cfg.narrow_corridor_range_m[1])
    reach_lo = -half_x + cfg.side_margin_m + t / 2
    reach_hi = half_x - cfg.side_margin_m - t / 2 - corridor
    x1 = reach_lo + jax.random.uniform(k_wall, ()) * jnp.maximum(reach_hi - reach_lo, 0.0)
    x2 = x1 + corridor
    width = narrow_gap_width(cfg, jax.random.uniform(
        k_w, (2,), minval=cfg.narrow_gap_width_range_m[0], maxval=cfg.narrow_gap_width_range_m[1]))
    # Gap centres on opposite halves: |y| in [offset / 2, half_y - width / 2].
    low = cfg.narrow_gap_offset_m / 2
    mag = low + jax.random.uniform(k_y, (2,)) * jnp.maximum(half_y - width / 2 - low, 0.0)
    side = jnp.where(jax.random.bernoulli(k_side), 1.0, -1.0)
    mid = jnp.stack([side, -side]) * mag
    g_lo, g_hi = mid - width / 2, mid + width / 2
    wc, wh, wy, wv = _walls(cfg, half_x, half_y, True, x1, g_lo[0], g_hi[0], half_y)
    for slot, (y0, y1) in ((6, (-half_y, g_lo[1])), (7, (g_hi[1], half_y))):
        c, h = _box(x2 - t / 2, x2 + t / 2, y0, y1)
        valid = h[1] > 1e-6  # a gap at the enclosure leaves no wall on that side
        wc = wc.at[slot].set(jnp.where(valid, c, wc[slot]))
        wh = wh.at[slot].set(jnp.where(valid, h, wh[slot]))
        wv = wv.at[slot].set(valid)
    start_box, _ = _sides(cfg, half_x, half_y, x1)
    _, goal_box = _sides(cfg, half_x, half_y, x2)
    start, goal = _sample_pair(k_pair, cfg, start_box, goal_box)
    bounds = jnp.stack([jnp.stack([-half_x, -half_y]), jnp.stack([half_x, half_y])])
    return _finish(cfg, (wc, wh, wy, wv), _parked_cylinders(cfg), start, goal, bounds,
                   jnp.stack([x1, g_lo[0], g_hi[0]]), True)


def dynamic_slots(cfg: ArenaConfig) -> int:
    """Cylinders a dynamic layout can hold: the top of `dynamic_num_cylinders`, capped by
    `max_cylinders` (static)."""
    return min(cfg.dynamic_num_cylinders[1], cfg.max_cylinders)


def dynamic_layout(cfg: ArenaConfig, key) -> Layout:
    """`random`'s room with `dynamic_num_cylinders` moving cylinders (moved by
    `mjxnav.sim.motion`), each of radius in `dynamic_cylinder_radius_range_m`, a speed in
    `dynamic_speed_range_mps` and a uniform direction.

    At t = 0 they are placed as `clutter`'s discs (clear of start, goal, enclosure, interior
    wall and each other by a passage wider than the vehicle: a path exists), and each one also
    `speed x dynamic_start_clear_s` farther from the start: since a bounce keeps the speed,
    no cylinder reaches the start footprint (plus `clearance_m`) within that time. Counts are
    capped by the slots (`dynamic_slots`); a cylinder with no clear one among its
    `dynamic_placement_tries` candidates stays parked.
    """
    if key is None:
        key = jax.random.PRNGKey(0)
    k_room, k_n, k_r, k_speed, k_dir, k_pos = jax.random.split(key, 6)
    room = _random_room(cfg, k_room)
    n = dynamic_slots(cfg)
    count = jax.random.randint(k_n, (), min(cfg.dynamic_num_cylinders[0], n), n + 1)
    radius = jax.random.uniform(k_r, (n,), minval=cfg.dynamic_cylinder_radius_range_m[0],
                                maxval=cfg.dynamic_cylinder_radius_range_m[1])
    speed = jax.random.uniform(k_speed, (n,), minval=cfg.dynamic_speed_range_mps[0],
                               maxval=cfg.dynamic_speed_range_mps[1])
    angle = jax.random.uniform(k_dir, (n,), minval=-jnp.pi, maxval=jnp.pi)
    centers, placed = _place_discs(cfg, k_pos, room, radius, jnp.arange(n) < count,
                                   speed * cfg.dynamic_start_clear_s,
                                   cfg.dynamic_placement_tries)
    cc, cr, cv = _parked_cylinders(cfg)
    cc = cc.at[:n].set(jnp.where(placed[:, None], centers, cc[:n]))
    cr = cr.at[:n].set(jnp.where(placed, radius, cr[:n]))
    cv = cv.at[:n].set(placed)
    velocity = speed[:, None] * jnp.stack([jnp.cos(angle), jnp.sin(angle)], axis=-1)
    cyl_velocity = jnp.zeros((cfg.max_cylinders, 2)).at[:n].set(
        jnp.where(placed[:, None], velocity, 0.0))
    return _finish(cfg, room["walls"], (cc, cr, cv), room["start"], room["goal"],
                   room["bounds"], room["gap"], True, cyl_velocity)


def levels_layout(cfg: ArenaConfig, key) -> Layout:
    """A draw of the `levels` training mix (`mjxnav.scenarios.LEVELS_MIX`)."""
    if key is None:
        key = jax.random.PRNGKey(0)
    return sampler(scenarios.LEVELS_MIX, cfg)(key)
