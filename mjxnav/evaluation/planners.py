"""Two reference planners, flown by the same `NavEnv` + controller and scored by the same
`mjxnav.evaluate` harness as a learned policy (they implement its `Actor` interface).

Both output the policy's action: a normalized velocity command in [-1, 1]^2 that the env
multiplies by `max_speed_cmd_mps` (3 m/s) and hands to the cascaded controller, in the frame of
`EnvConfig.obs_frame`. The LiDAR planner flies either frame (in "heading" its scan, goal offset,
velocity and action all lie in the heading frame, and `heading_rad` is not used); the
privileged planner plans and steers in the world frame of the map and knows no heading, so it
takes "world" only.

- `PrivilegedPlanner` (an upper bound: it knows the map). At reset it rasterizes the layout
  onto a `grid_cells` x `grid_cells` grid over the flight region, blocks every cell whose
  center is closer than `vehicle_radius_m + margin_m` to an obstacle (or outside the flight
  region), charges a traversal cost that rises near obstacles, and computes the cost-to-go to
  the goal with a Bellman-Ford / Dijkstra relaxation over the 8-connected grid
  (`distance_field`, a `lax.while_loop` of vectorized sweeps until nothing changes). Each step
  it steers toward the lowest cost-to-go among `directions` points on a circle of radius
  `lookahead_m` around the vehicle (pure pursuit on the field), at a cruise speed that slows
  with the remaining cost-to-go, near obstacles and in sharp turns; inside the goal region it
  aims at the goal's center and stops there. It reads the vehicle's position and velocity
  from `info["nav"].prev_xy` / `info["nav"].prev_velocity` (the env's state at the end of the last
  step) and the layout from `info["nav"].layout`. The plan is made for the trial's layout at
  reset; after the first episode ends the env draws fresh layouts that the evaluation does
  not score, and the planner is not replanned for them.
- `LidarPlanner` (the classical baseline a learned policy must beat). It reads only the
  observation: the 417 ranges, the goal offset and the velocity. A VFH-style direction choice
  on the scan's free distances (how far the vehicle's footprint can travel along each of
  `directions` headings before it touches a scan point) with a Bug-style wall-following mode:
  in `GO` mode it takes the admissible heading closest to the goal; when that heading turns
  more than `follow_enter_deg` away from the goal it commits to a side and follows the
  obstacle (`FOLLOW`: the first admissible heading rotating from the goal direction toward
  that side, keeping `follow_standoff_m` from the wall, so the gap shows up, and creeping
  into corners where a gap may hide), turns back at a dead end (nothing admissible up to the
  blind sector) and returns to `GO` once the goal direction is free far ahead and the vehicle
  is closer to the goal than where it began following (Bug2's leave rule). Its only memory
  is (mode, side, distance at the hit point) per env, carried in the rollout. It knows the
  vehicle's heading as the constant `heading_rad` (the controller holds it), nothing else.

Shapes: every public function takes one environment (vmap it); `init` / `act` are the batched
`Actor` methods. Units: metres, seconds, radians unless a name says `_deg`.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import struct

from mjxnav.config import EnvConfig
from mjxnav.sim import arena, lidar
from mjxnav.sim.rotations import wrap_angle
from mjxnav.task import observation

_BIG = 1e6
"""Cost-to-go of blocked or unreachable cells (finite, so that interpolation stays finite)."""

# 8-connected neighbor offsets (di along x, dj along y).
_OFFSETS = ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1))


# ------------------------------------------------------------------------------ the grid


@struct.dataclass
class Grid:
    """A square-celled grid over a layout's flight region. G = cells per side."""

    origin: jax.Array  # (2,) m, center of cell (0, 0): the region's lower-left corner
    cell_m: jax.Array  # () m, cell side
    blocked: jax.Array  # (G, G) bool, [i, j] is the cell at origin + cell_m * (i, j)
    cost: jax.Array  # (G, G) traversal cost per metre (>= 1)


def cell_centers(origin: jax.Array, cell_m: jax.Array, cells: int) -> jax.Array:
    """(G, G, 2) world xy of the cell centers; [i, j] = origin + cell_m * (i, j)."""
    idx = jnp.arange(cells, dtype=jnp.float32)
    return origin + cell_m * jnp.stack(jnp.meshgrid(idx, idx, indexing="ij"), axis=-1)


def occupancy_grid(layout: arena.Layout, cells: int, inflate_m: float, soft_m: float,
                   soft_cost: float) -> Grid:
    """Rasterize one layout: cells closer than `inflate_m` to an obstacle or outside the
    flight region are blocked; the traversal cost per metre is 1 + soft_cost * s^2 with s
    falling linearly from 1 at `inflate_m` to 0 at `inflate_m + soft_m` (paths keep off walls
    where there is room and take the middle of a gap). The grid's side is the region's longer
    side; cells beyond the shorter one lie outside the region and are blocked."""
    lo, hi = layout.bounds[0], layout.bounds[1]
    cell = jnp.max(hi - lo) / (cells - 1)
    centers = cell_centers(lo, cell, cells)
    flat = centers.reshape(-1, 2)
    d_obs = jax.vmap(lambda p: arena.distance_to_obstacles(layout, p))(flat)
    # The flight region's edges count as obstacles too (leaving it ends the episode).
    d_edge = jnp.min(jnp.concatenate([flat - lo, hi - flat], axis=-1), axis=-1)
    d = jnp.minimum(d_obs, d_edge).reshape(cells, cells)
    blocked = d < inflate_m
    s = jnp.clip((inflate_m + soft_m - d) / soft_m, 0.0, 1.0)
    return Grid(origin=lo, cell_m=cell, blocked=blocked, cost=1.0 + soft_cost * s * s)


def _shift(a: jax.Array, di: int, dj: int, fill) -> jax.Array:
    """b[i, j] = a[i + di, j + dj], `fill` outside the array."""
    g0, g1 = a.shape
    padded = jnp.pad(a, 1, constant_values=fill)
    return padded[1 + di:1 + di + g0, 1 + dj:1 + dj + g1]


def distance_field(grid: Grid, goal: jax.Array, max_sweeps: int = 2048) -> jax.Array:
    """(G, G) cost-to-go from every cell to the goal over the 8-connected grid: the least sum
    over a path's moves of (move length in m) x (mean traversal cost of its two cells),
    `_BIG` for blocked or unreachable cells. Seeded with the straight distance at the free
    cells within 1.5 cells of the goal, relaxed by vectorized Bellman-Ford sweeps (every cell
    takes the best of its 8 neighbors at once) in a `lax.while_loop` until a sweep changes
    nothing; that is Dijkstra's fixed point, reached after at most as many sweeps as the
    longest shortest path has moves."""
    cells = grid.blocked.shape[0]
    centers = cell_centers(grid.origin, grid.cell_m, cells)
    d_goal = jnp.linalg.norm(centers - goal, axis=-1)
    seed = (d_goal <= 1.5 * grid.cell_m) & ~grid.blocked
    field0 = jnp.where(seed, d_goal, jnp.inf)
    # Edge weights: move length times the mean cost of the two cells (inf into blocked ones).
    cost = jnp.where(grid.blocked, jnp.inf, grid.cost)
    weights = [grid.cell_m * math.hypot(di, dj) * 0.5 * (cost + _shift(cost, di, dj, jnp.inf))
               for di, dj in _OFFSETS]

    def sweep(field):
        best = field
        for (di, dj), w in zip(_OFFSETS, weights):  # 8 neighbors: a static unroll, not cells
            best = jnp.minimum(best, _shift(field, di, dj, jnp.inf) + w)
        return jnp.where(grid.blocked, jnp.inf, best)

    def cond(carry):
        _, changed, k = carry
        return changed & (k < max_sweeps)

    def body(carry):
        field, _, k = carry
        new = sweep(field)
        return new, jnp.any(new < field), k + 1

    field, _, _ = jax.lax.while_loop(cond, body, (field0, jnp.array(True), jnp.array(0)))
    return jnp.where(jnp.isfinite(field), field, _BIG)


def sample_field(field: jax.Array, origin: jax.Array, cell_m: jax.Array, xy: jax.Array) -> jax.Array:
    """Bilinear interpolation of a (G, G) field at world points xy (..., 2); points outside the
    grid read the nearest edge cell."""
    cells = field.shape[0]
    u = jnp.clip((xy - origin) / cell_m, 0.0, cells - 1.000001)
    i0 = jnp.floor(u).astype(jnp.int32)
    f = u - i0
    i, j = i0[..., 0], i0[..., 1]
    fx, fy = f[..., 0], f[..., 1]
    return ((1 - fx) * (1 - fy) * field[i, j] + fx * (1 - fy) * field[i + 1, j]
            + (1 - fx) * fy * field[i, j + 1] + fx * fy * field[i + 1, j + 1])


def _turn_factor(heading: jax.Array, velocity: jax.Array) -> jax.Array:
    """Speed factor in [0.3, 1] for a new heading (2,) against the velocity (2,) m/s: the
    velocity loop needs about 0.5 s to follow a step, so sharp turns are taken slowly."""
    v_norm = jnp.linalg.norm(velocity)
    cos_turn = jnp.where(v_norm > 0.2, heading @ velocity / jnp.maximum(v_norm, 1e-6), 1.0)
    return jnp.clip(0.5 + 0.5 * cos_turn, 0.3, 1.0)


# ------------------------------------------------------------------ the privileged planner


@struct.dataclass
class FieldPlan:
    """The privileged planner's carry: one layout's cost-to-go (leading batch axis N)."""

    field: jax.Array  # (G, G) cost-to-go, m (weighted)
    origin: jax.Array  # (2,) m
    cell_m: jax.Array  # () m


@dataclasses.dataclass(frozen=True)
class PrivilegedPlanner:
    """Shortest path on the known map (see the module docstring)."""

    env_config: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    grid_cells: int = 160
    """Cells per side of the grid (0.038 m cells in a 6 m arena, 0.075 m in 12 m, 0.126 m open)."""
    margin_m: float = 0.02
    """Cells closer than vehicle_radius_m + this to an obstacle are blocked. Small: the random
    arenas guarantee only 0.6 m corridors between obstacles for the 0.5 m vehicle; the
    raised cost beyond keeps paths away from walls wherever there is room."""
    soft_m: float = 0.6
    """Width of the raised-cost band beyond the blocked cells."""
    soft_cost: float = 20.0
    """Extra cost per metre at the blocked cells' edge (falls quadratically to 0)."""
    cruise_mps: float = 2.0
    """Speed command away from the goal and from obstacles."""
    goal_gain_per_s: float = 1.5
    """Speed <= this x the remaining cost-to-go: a smooth stop at the goal's center."""
    clearance_gain_per_s: float = 2.5
    """Speed <= 0.3 m/s + this x (clearance - margin_m): slower close to walls."""
    lookahead_m: float = 0.4
    """Radius of the pursuit circle."""
    directions: int = 64
    """Candidate headings on the pursuit circle."""
    max_sweeps: int = 2048

    def __post_init__(self):
        if self.env_config.obs_frame != "world":
            raise ValueError("the privileged planner commands world-frame velocities: it needs "
                             f"env.obs_frame 'world' (got {self.env_config.obs_frame!r})")

    @property
    def source(self) -> str:
        return "planner:privileged"

    def describe(self) -> dict:
        return {"name": "privileged", **{f.name: getattr(self, f.name)
                                          for f in dataclasses.fields(self) if f.name != "env_config"}}

    def plan(self, layout: arena.Layout) -> FieldPlan:
        """The cost-to-go of one layout (computed once per episode, at reset)."""
        inflate = self.env_config.arena.vehicle_radius_m + self.margin_m
        grid = occupancy_grid(layout, self.grid_cells, inflate, self.soft_m, self.soft_cost)
        return FieldPlan(distance_field(grid, layout.goal, self.max_sweeps), grid.origin, grid.cell_m)

    def command(self, plan: FieldPlan, layout: arena.Layout, xy: jax.Array,
                velocity: jax.Array, penalty: jax.Array | None = None,
                goal_penalty: jax.Array | None = None) -> jax.Array:
        """(2,) action in [-1, 1] at position xy (2,) m and velocity (2,) m/s, for one env.
        `penalty` (directions,) adds a cost to each pursuit heading and a positive
        `goal_penalty` forbids the straight run at the goal (moving obstacles,
        `mjxnav.evaluation.planners_dynamic`)."""
        angles = jnp.arange(self.directions) * (2 * jnp.pi / self.directions)
        dirs = jnp.stack([jnp.cos(angles), jnp.sin(angles)], axis=-1)  # (K, 2)
        far = sample_field(plan.field, plan.origin, plan.cell_m, xy + self.lookahead_m * dirs)
        near = sample_field(plan.field, plan.origin, plan.cell_m, xy + 0.5 * self.lookahead_m * dirs)
        # A heading whose halfway point is blocked cuts a corner: never take it.
        score = far + jnp.where(near >= 0.5 * _BIG, _BIG, 0.0)
        score = score if penalty is None else score + penalty
        here = sample_field(plan.field, plan.origin, plan.cell_m, xy)
        to_goal = layout.goal - xy
        dist = jnp.linalg.norm(to_goal)
        # Inside the goal region (clear of obstacles by construction) or within the lookahead
        # of its center along the field, aim straight at the center.
        direct = ((dist < self.env_config.goal_radius_m) | (here < 1.5 * self.lookahead_m)) & (
            here < 0.5 * _BIG)
        direct = direct if goal_penalty is None else direct & (goal_penalty <= 0)
        heading = jnp.where(direct, to_goal / jnp.maximum(dist, 1e-6), dirs[jnp.argmin(score)])
        clearance = (arena.distance_to_obstacles(layout, xy)
                     - self.env_config.arena.vehicle_radius_m)
        # The cost-to-go overstates the distance near walls (their raised cost): on the final
        # approach the straight distance sets the stopping speed (Table 3's goals lie 0.5 m
        # from the room's wall).
        remaining = jnp.where(direct | (here >= 0.5 * _BIG), dist, here)
        speed = jnp.minimum(self.cruise_mps, self.goal_gain_per_s * remaining)
        speed = jnp.minimum(speed, 0.3 + self.clearance_gain_per_s * jnp.maximum(
            clearance - self.margin_m, 0.0))
        speed = speed * _turn_factor(heading, velocity)
        speed = jnp.where(dist < 0.05, 0.0, speed)
        return jnp.clip(heading * speed / self.env_config.max_speed_cmd_mps, -1.0, 1.0)

    # Actor interface (batched)
    def init(self, params, layouts, obs):
        return jax.vmap(self.plan)(layouts)

    def act(self, params, carry, obs, info, key):
        return jax.vmap(self.command)(carry, info["nav"].layout, info["nav"].prev_xy,
                                      info["nav"].prev_velocity), carry


# ---------------------------------------------------------------------- the LiDAR planner

GO, FOLLOW = 0, 1
"""LidarPlanner modes."""


@struct.dataclass
class BugState:
    """The LiDAR planner's per-env memory."""

    mode: jax.Array  # () int32, GO or FOLLOW
    side: jax.Array  # () float32, +1: search counter-clockwise from the goal direction, -1: clockwise
    d_enter: jax.Array  # () float32 m, distance to the goal when FOLLOW began (Bug2's hit point)


def free_distances(points: jax.Array, hit: jax.Array, dirs: jax.Array, radius_m: float,
                   range_m: float) -> jax.Array:
    """(J,) how far a disc of `radius_m` can move from the origin along each unit direction
    dirs (J, 2) before it touches one of the scan points (B, 2) (relative to the vehicle, m)
    whose `hit` (B,) is True; `range_m` where nothing blocks (nothing is known farther); negative
    when a point already lies inside the disc ahead."""
    along = dirs @ points.T  # (J, B)
    across = dirs[:, 0:1] * points[None, :, 1] - dirs[:, 1:2] * points[None, :, 0]
    blocks = hit[None, :] & (jnp.abs(across) < radius_m) & (along > 0)
    reach = along - jnp.sqrt(jnp.maximum(radius_m ** 2 - across ** 2, 0.0))
    return jnp.minimum(jnp.min(jnp.where(blocks, reach, jnp.inf), axis=-1), range_m)


@dataclasses.dataclass(frozen=True)
class LidarPlanner:
    """VFH direction choice with Bug-style wall following; observation only (module docstring)."""

    env_config: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    heading_rad: float = 0.0
    """The vehicle's heading, held by the controller (the generated arenas start at yaw 0; a
    real vehicle knows it from its compass). Needed to put the body-frame scan into the
    world frame of the goal offset; the layout is never read. Unused with obs_frame "heading",
    where the goal offset already lies in the scan's frame."""
    directions: int = 120
    """Candidate headings (3 degrees apart)."""
    beam_stride: int = 2
    """Use every this-th beam as an obstacle point (1.3 deg apart: 11 cm at 5 m)."""
    margin_m: float = 0.1
    """Footprint radius for admissibility: vehicle_radius_m + this."""
    need_m: float = 1.0
    """A heading is admissible if the footprint can travel this far (or to the goal)."""
    follow_standoff_m: float = 0.9
    """In FOLLOW mode the wall is kept this far (a wider footprint for sliding headings)."""
    pass_need_m: float = 2.0
    """In FOLLOW mode a heading with the narrow footprint free this far is an opening (a gap)."""
    creep_need_m: float = 1.0
    """In FOLLOW mode, when no heading passes the two tests above, a heading with the narrow
    footprint free this far still is (it creeps into corners, where a gap may hide); only
    when none is left is it a dead end. 0 turns creeping off. Tuning layouts: 0 -> 89.5 %,
    0.6 -> 92.5 %, 1.0 -> 95 %, 1.5 -> 94 % success."""
    follow_max_turn_deg: float = 180.0
    """FOLLOW searches headings up to this far from the goal direction toward its side (the
    blind rear sector limits it further). 240 (to back away from walls) measured worse on the
    tuning layouts: 84 % success against 92 %."""
    leave_need_m: float = 3.0
    """FOLLOW returns to GO only if the heading near the goal direction is free this far (or
    to the goal): a heading that merely slides along the wall does not count."""
    leave_progress_m: float = 0.3
    """... and only this much closer to the goal than where FOLLOW began (Bug2's leave rule:
    without it, a goal far along the wall pulls the planner back and forth)."""
    follow_enter_deg: float = 50.0
    """GO switches to FOLLOW when its best heading is this far from the goal direction."""
    follow_exit_deg: float = 15.0
    """FOLLOW returns to GO when a heading this close to the goal direction is admissible."""
    blind_deg: float = 120.0
    """Headings farther than this from the vehicle's heading are never taken (the rear 90
    degrees are not scanned; a margin for the footprint's width)."""
    cruise_mps: float = 2.0
    goal_gain_per_s: float = 1.2
    """Speed <= this x the distance to the goal."""
    free_gain_per_s: float = 1.2
    """Speed <= this x the free distance along the chosen heading."""
    clearance_gain_per_s: float = 2.0
    """Speed <= 0.8 m/s + this x (nearest return - footprint radius)."""
    repulsion: float = 0.8
    """The heading is bent away from the nearest return by this x (standoff - its range) /
    standoff when it is closer than `follow_standoff_m`: the planner keeps off walls it
    already slides along, and centers itself in gaps."""

    @property
    def source(self) -> str:
        return "planner:lidar"

    def describe(self) -> dict:
        return {"name": "lidar", **{f.name: getattr(self, f.name)
                                     for f in dataclasses.fields(self) if f.name != "env_config"}}

    def decide(self, state: BugState, obs: jax.Array) -> tuple[jax.Array, BugState]:
        """(2,) action in [-1, 1] and the next state, for one env, from its observation (423,)."""
        cfg = self.env_config
        rng = cfg.lidar.range_m
        obs_layout = observation.layout(cfg)
        goal = obs_layout.decode(obs, "goal")
        velocity = obs_layout.decode(obs, "velocity")
        ranges = obs_layout.decode(obs, "lidar")[::self.beam_stride]
        # The beams in the frame of the goal offset, the velocity and the action.
        heading = self.heading_rad if obs_layout.frame == "world" else 0.0
        beam_angle = heading + lidar.beam_angles(cfg.lidar)[::self.beam_stride]
        points = ranges[:, None] * jnp.stack([jnp.cos(beam_angle), jnp.sin(beam_angle)], -1)
        hit = ranges < rng * (1 - 1e-6)

        angles = jnp.arange(self.directions) * (2 * jnp.pi / self.directions) - jnp.pi
        dirs = jnp.stack([jnp.cos(angles), jnp.sin(angles)], axis=-1)
        radius = cfg.arena.vehicle_radius_m + self.margin_m
        free = free_distances(points, hit, dirs, radius, rng)
        free_wide = free_distances(points, hit, dirs, self.follow_standoff_m, rng)
        visible = jnp.abs(wrap_angle(angles - heading)) <= jnp.deg2rad(self.blind_deg)

        dist = jnp.linalg.norm(goal)
        goal_dir = jnp.arctan2(goal[1], goal[0])
        delta = wrap_angle(angles - goal_dir)  # (J,) signed turn from the goal direction
        need = jnp.minimum(self.need_m, dist)
        ok_go = visible & (free >= need)
        ok_follow = visible & ((free_wide >= need) | (free >= jnp.minimum(self.pass_need_m, dist)))

        # GO: the admissible heading closest to the goal direction, either side.
        go_cost = jnp.where(ok_go, jnp.abs(delta), jnp.inf)
        j_go = jnp.argmin(go_cost)
        # FOLLOW: the first admissible heading rotating from the goal toward `side`, at most
        # follow_max_turn_deg (beyond is a dead end: turn back).
        turn = jnp.mod(state.side * delta, 2 * jnp.pi)
        ahead = turn <= jnp.deg2rad(self.follow_max_turn_deg)
        follow_cost = jnp.where(ok_follow & ahead, turn, jnp.inf)
        creep_cost = jnp.where(visible & ahead & (free >= jnp.minimum(self.creep_need_m, dist))
                               & (self.creep_need_m > 0), turn, jnp.inf)
        j_follow = jnp.where(jnp.isfinite(jnp.min(follow_cost)), jnp.argmin(follow_cost),
                             jnp.argmin(creep_cost))
        dead_end = ~jnp.isfinite(jnp.min(creep_cost)) & ~jnp.isfinite(jnp.min(follow_cost))

        # Entering FOLLOW: the side with more room along the obstacle (where more of a wall is
        # left, its gap more likely lies), else the side GO was already turning to.
        def room(sign):
            return jnp.max(jnp.where(jnp.abs(wrap_angle(delta - sign * jnp.pi / 2)) < 0.3, free_wide, -1.0))

        lean = jnp.where(delta[j_go] >= 0, 1.0, -1.0)
        room_side = jnp.where(room(1.0) > room(-1.0), 1.0, -1.0)
        new_side = jnp.where(jnp.abs(room(1.0) - room(-1.0)) > 1.0, room_side, lean)

        go_blocked = ~jnp.isfinite(go_cost[j_go])
        turned_away = jnp.abs(delta[j_go]) > jnp.deg2rad(self.follow_enter_deg)
        enter = (state.mode == GO) & (go_blocked | turned_away)
        leave_cost = jnp.where(visible & (free >= jnp.minimum(self.leave_need_m, dist)),
                               jnp.abs(delta), jnp.inf)
        leave = ((state.mode == FOLLOW) & (jnp.min(leave_cost) <= jnp.deg2rad(self.follow_exit_deg))
                 & (dist < state.d_enter - self.leave_progress_m))
        mode = jnp.where(enter, FOLLOW, jnp.where(leave, GO, state.mode))
        side = jnp.where(enter, new_side, jnp.where((mode == FOLLOW) & dead_end, -state.side, state.side))

        j = jnp.where(mode == GO, j_go, j_follow)
        stuck = jnp.where(mode == GO, go_blocked, dead_end)
        # Nowhere admissible: creep along the freest visible heading.
        j = jnp.where(stuck, jnp.argmax(jnp.where(visible, free, -jnp.inf)), j)
        i_near = jnp.argmin(jnp.where(hit, ranges, jnp.inf))
        nearest = jnp.where(hit[i_near], ranges[i_near], rng)
        away = -points[i_near] / jnp.maximum(ranges[i_near], 1e-6)
        push = self.repulsion * jnp.maximum(self.follow_standoff_m - nearest, 0.0) / self.follow_standoff_m
        heading = dirs[j] + push * away
        heading = heading / jnp.maximum(jnp.linalg.norm(heading), 1e-6)
        speed = jnp.minimum(self.cruise_mps, self.goal_gain_per_s * dist)
        speed = jnp.minimum(speed, self.free_gain_per_s * jnp.maximum(free[j], 0.0))
        speed = jnp.minimum(speed, 0.8 + self.clearance_gain_per_s * jnp.maximum(nearest - radius, 0.0))
        speed = speed * _turn_factor(heading, velocity)
        speed = jnp.where(stuck, jnp.minimum(speed, 0.3), speed)
        action = jnp.clip(heading * speed / cfg.max_speed_cmd_mps, -1.0, 1.0)
        d_enter = jnp.where(enter, dist, state.d_enter)
        return action, BugState(mode=mode.astype(jnp.int32), side=side.astype(jnp.float32),
                                d_enter=d_enter.astype(jnp.float32))

    # Actor interface (batched)
    def init(self, params, layouts, obs):
        n = obs.shape[0]
        return BugState(mode=jnp.full((n,), GO, jnp.int32), side=jnp.ones((n,), jnp.float32),
                        d_enter=jnp.full((n,), jnp.inf, jnp.float32))

    def act(self, params, carry, obs, info, key):
        action, carry = jax.vmap(self.decide)(carry, obs)
        return action, carry


PLANNERS = {"privileged": PrivilegedPlanner, "lidar": LidarPlanner}


def make(name: str, env_config: EnvConfig | None = None, **overrides):
    """A planner by name ("privileged" or "lidar") for an env config, fields overridden."""
    if name not in PLANNERS:
        raise ValueError(f"planner must be one of {', '.join(PLANNERS)} (got {name!r})")
    return PLANNERS[name](env_config=env_config or EnvConfig(), **overrides)
