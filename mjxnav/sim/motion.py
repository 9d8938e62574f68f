"""Moving obstacles (issue 39's `dynamic` level): the cylinders' motion, one control period a call.

A cylinder with a non-zero `Layout.cyl_velocity` (C, 2) m/s moves in a straight line at that
velocity and bounces off:
- the flight region's edges (`Layout.bounds`, the enclosure's inner faces in the generated
  rooms) and the interior wall's faces (x = gap[0] +- wall_thickness / 2 when `has_gap`): a
  cylinder stays on the side of the interior wall where it is, so it never enters the gap
  (it may pass in front of it). A wall bounce is the mirror image of the overshoot, so the
  motion is the unfolded straight line and continuous in the positions;
- each other: at the first contact of two valid cylinders within the period (both moving
  straight on), each one that moves into the other turns back (its velocity reversed) from
  that instant. A reflection about the contact normal would be the physical bounce, but
  billiards of discs are chaotic: rounding differences between two float32 implementations
  (XLA and NumPy, MJX and C MuJoCo) grow by a factor at every such bounce, and after a few
  hundred steps they no longer agree (measured: 1.5 cm after 500 steps). Turning back
  forgets the contact geometry, so the motion is a piecewise isometry whose rounding errors
  stay rounding errors. Walls and reversals keep every cylinder's speed, so a cylinder never
  travels more than speed x t from where it began (what the `dynamic` generator's start
  clearance relies on). Splitting the period at the contact keeps the motion continuous in
  the positions.

Order within a control period of `dt_s`: the contacts between cylinders, then the wall
reflections of the resulting displacement. Static cylinders (zero
velocity) and parked slots are left exactly as they are, so a layout without motion passes
through unchanged, bit for bit.

`advance(layout, dt_s, wall_thickness_m, xp)` is written once for `jax.numpy` and NumPy
(`xp=np`, with float32 arrays: the renderer's twin). The two agree to float32 rounding, which
contact times can amplify (to 1e-4 m over 500 steps); where agreement must be exact, in the
C MuJoCo sim-to-sim loop (`mjxnav.deploy.sim2sim`), the cylinders' paths come from
`Moving.trajectory`, the JAX function itself, computed before the loop (bit for bit NavEnv's).
The stage `NavEnv` runs is chosen at build time (`stage`): `Static` (the identity: static
scenarios run the program they ran before moving obstacles existed) or `Moving`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjxnav import scenarios
from mjxnav.config import EnvConfig, parse_arena_mix
from mjxnav.sim.layout import Layout


def advance(layout: Layout, dt_s: float, wall_thickness_m: float, xp: Any = jnp) -> Layout:
    """The layout one period `dt_s` later: cylinders moved and bounced (module docstring).
    One layout (vmap for batches); `xp` is `jax.numpy` or NumPy."""
    p, v, r = layout.cyl_center, layout.cyl_velocity, layout.cyl_radius
    valid = layout.cyl_valid
    n = r.shape[-1]
    # Bounces between cylinders: the earliest contact of each one within the period, at time
    # tau (C,), where its velocity turns back if it moves into the other; it flies v tau, then
    # -v (dt - tau). A contact at the period's end (tau = dt) and
    # none give the same place, so the motion stays continuous in the positions.
    d = p[:, None, :] - p[None, :, :]  # (C, C, 2), from j to i
    w = v[:, None, :] - v[None, :, :]  # (C, C, 2), velocity of i relative to j
    reach = r[:, None] + r[None, :]
    a = xp.sum(w * w, axis=-1)
    b = xp.sum(d * w, axis=-1)  # half the linear coefficient
    c = xp.sum(d * d, axis=-1) - reach * reach
    disc = b * b - a * c
    # The smaller root c / (-b + sqrt(disc)) (b < 0 for an approach): no cancellation.
    tau = xp.where(c <= 0, 0.0, c / xp.maximum(-b + xp.sqrt(xp.maximum(disc, 0.0)), 1e-12))
    pair = ~xp.eye(n, dtype=bool) & valid[:, None] & valid[None, :]
    contact = pair & (b < 0) & (disc >= 0) & (tau < dt_s)
    tau = xp.where(contact, xp.maximum(tau, 0.0), dt_s)
    first = xp.argmin(tau, axis=1)  # (C,)
    tau_i = xp.min(tau, axis=1)
    hit = xp.any(contact, axis=1)
    rows = xp.arange(n)
    normal = d[rows, first] + w[rows, first] * tau_i[:, None]
    normal = normal / xp.maximum(xp.sqrt(xp.sum(normal * normal, axis=-1)), 1e-9)[:, None]
    vn = xp.sum(v * normal, axis=-1)
    into = hit & (vn < 0)
    bounced = xp.where(into[:, None], -v, v)
    p1 = p + v * tau_i[:, None] + bounced * (dt_s - tau_i)[:, None]
    v = bounced
    # The step, mirrored at the region's edges and the interior wall's faces.
    lo = layout.bounds[0][None, :] + r[:, None]  # (C, 2)
    hi = layout.bounds[1][None, :] - r[:, None]
    wall_x = layout.gap[0]
    reach = wall_thickness_m / 2 + r
    right = p[:, 0] > wall_x
    lo_x = xp.where(layout.has_gap & right, xp.maximum(lo[:, 0], wall_x + reach), lo[:, 0])
    hi_x = xp.where(layout.has_gap & ~right, xp.minimum(hi[:, 0], wall_x - reach), hi[:, 0])
    lo = xp.stack([lo_x, lo[:, 1]], axis=-1)
    hi = xp.stack([hi_x, hi[:, 1]], axis=-1)
    over = (p1 > hi) & (v > 0)
    under = (p1 < lo) & (v < 0)
    p1 = xp.where(over, 2 * hi - p1, xp.where(under, 2 * lo - p1, p1))
    v = xp.where(over | under, -v, v)
    moving = (valid & xp.any(v != 0, axis=-1))[:, None]
    return layout.replace(cyl_center=xp.where(moving, p1, p),
                          cyl_velocity=xp.where(moving, v, layout.cyl_velocity))


def moves(layout: Layout) -> bool:
    """Whether a (concrete, possibly batched) layout has a moving cylinder (host-side check)."""
    velocity = np.asarray(layout.cyl_velocity)
    valid = np.asarray(layout.cyl_valid)
    return bool(np.any(valid[..., None] & (velocity != 0)))


def scenario_moves(spec: str) -> bool:
    """Whether a scenario name or mix ("random:1,dynamic:1") has a scenario with moving
    obstacles (`mjxnav.scenarios.Scenario.moves`)."""
    names, _ = parse_arena_mix(spec)
    return any(scenarios.get(name).moves for name in names)


@dataclasses.dataclass(frozen=True)
class Static:
    """No obstacle moves: every method is the identity (the program of a static scenario)."""

    moving = False

    def advance(self, layout: Layout) -> Layout:
        return layout

    def advance_steps(self, layout: Layout, steps) -> Layout:
        return layout


@dataclasses.dataclass(frozen=True)
class Moving:
    """Cylinders move by `advance` every control period of `dt_s`."""

    dt_s: float
    wall_thickness_m: float
    moving = True

    def advance(self, layout: Layout) -> Layout:
        """One control period later (jitted as its own call, named `obstacle_motion`)."""
        return _jitted(layout, self.dt_s, self.wall_thickness_m)

    def advance_steps(self, layout: Layout, steps) -> Layout:
        """`steps` (a traced int is fine) control periods later."""
        return jax.lax.fori_loop(0, steps, lambda _, lay: self.advance(lay), layout)

    def trajectory(self, layouts: Layout, steps: int) -> np.ndarray:
        """(steps, N, C, 2) m: the cylinders of a batch of layouts (leading axis N) after each
        of `steps` control periods, computed by the very function NavEnv's step runs (the C
        MuJoCo loop reads it, so that no JAX runs inside that loop)."""
        def body(lay, _):
            lay = jax.vmap(self.advance)(lay)
            return lay, lay.cyl_center

        _, centers = jax.jit(lambda lay: jax.lax.scan(body, lay, None, steps))(layouts)
        return np.asarray(centers)


def _obstacle_motion(layout, dt_s, wall_thickness_m):
    return advance(layout, dt_s, wall_thickness_m, jnp)


_jitted = jax.jit(_obstacle_motion, static_argnums=(1, 2))


def stage(config: EnvConfig, moving: bool | None = None) -> Static | Moving:
    """The motion stage of an environment: `Moving` when `moving` is True, or when it is None
    and `config.scenario` names a moving scenario; `Static` otherwise."""
    if moving is None:
        moving = scenario_moves(config.scenario)
    if not moving:
        return Static()
    return Moving(float(config.control_period_s), float(config.arena.wall_thickness_m))


# ------------------------------------------------------------------- C MuJoCo (mocap bodies)


def mocap_ids(mj_model, num_cylinders: int) -> np.ndarray:
    """(C,) mocap ids of the cylinder slots' bodies (`arena.CYLINDER_BODY`) in a model built by
    `arena.to_mjcf(..., mocap=True)`; ValueError if it has none."""
    body_name = "cylinder{}_body"  # arena.CYLINDER_BODY (this module sits below arena)
    bodies = [mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, body_name.format(i))
              for i in range(num_cylinders)]
    if min(bodies) < 0:
        raise ValueError("the model has no cylinder mocap bodies: build it with "
                         "arena.to_mjcf(..., mocap=True)")
    return np.asarray(mj_model.body_mocapid[bodies])


def write_mocap(data, ids: np.ndarray, layout: Layout) -> None:
    """Move the cylinders' mocap bodies of one C MuJoCo `data` to `layout`'s centers (the
    height stays); call `mujoco.mj_kinematics` (or step) before ray casts read `geom_xpos`."""
    data.mocap_pos[ids, :2] = np.asarray(layout.cyl_center, np.float64)
