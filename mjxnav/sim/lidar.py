"""Analytic 2-D LiDAR: exact ray casts against a Layout's wall boxes and cylinders.

The scan lies in the horizontal plane at the flight height (walls and cylinders are vertical
prisms that cross it, so the 2-D cut is exact; the vehicle's tilt is neglected, as a 2-D LiDAR
on a gimbal-free body would only see it as a small range scaling). Beam i points at
`yaw - fov/2 + i * fov / (num_beams - 1)`, counter-clockwise, both ends included: with the
defaults, 417 beams over 270 degrees, the rear 90 degrees unseen. A beam that hits nothing
within `range_m` reads `range_m`.

The kernels follow mujoco's `mjx/_src/ray.py`: one ray against one primitive in the
primitive's local frame, `inf` on a miss, `where` instead of `if`, a safe division; the scan
broadcasts beams against primitives, with no Python loop over either.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mjxnav.config import LidarConfig
from mjxnav.sim.layout import Layout

_TINY = 1e-12


def beam_angles(config: LidarConfig | None = None) -> jax.Array:
    """Beam directions relative to the body's forward axis (rad), shape (num_beams,)."""
    return (config or LidarConfig()).beam_angles(jnp)


def _safe_inv(x):
    """1 / x with |x| floored at a tiny value (keeping its sign): a ray parallel to a slab
    gets a huge but finite parameter instead of inf - inf = nan."""
    return 1.0 / jnp.where(jnp.abs(x) < _TINY, jnp.where(x < 0, -_TINY, _TINY), x)


def ray_box(px, py, dx, dy, cx, cy, hx, hy, yaw):
    """Distance along the unit ray (px, py) + t (dx, dy) to a 2-D box with center (cx, cy),
    half-extents (hx, hy) along its own axes and rotation yaw; inf on a miss, 0 if the origin
    is inside. Slab method in the box's frame; every argument broadcasts."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    ox0, oy0 = px - cx, py - cy
    ox, oy = c * ox0 + s * oy0, -s * ox0 + c * oy0
    ix, iy = _safe_inv(c * dx + s * dy), _safe_inv(-s * dx + c * dy)
    tx1, tx2 = (-hx - ox) * ix, (hx - ox) * ix
    ty1, ty2 = (-hy - oy) * iy, (hy - oy) * iy
    t_near = jnp.maximum(jnp.minimum(tx1, tx2), jnp.minimum(ty1, ty2))
    t_far = jnp.minimum(jnp.maximum(tx1, tx2), jnp.maximum(ty1, ty2))
    hit = (t_far >= t_near) & (t_far >= 0)
    return jnp.where(hit, jnp.maximum(t_near, 0.0), jnp.inf)


def ray_circle(px, py, dx, dy, cx, cy, radius):
    """Distance along the unit ray (px, py) + t (dx, dy) to a circle (a vertical cylinder's
    cut); inf on a miss, 0 if the origin is inside; every argument broadcasts.

    The discriminant is r^2 - (distance of closest approach)^2, computed from the closest-
    approach vector itself rather than as b^2 - c, which cancels catastrophically in float32
    for beams that pass near the rim."""
    mx, my = px - cx, py - cy
    b = mx * dx + my * dy
    qx, qy = mx - b * dx, my - b * dy
    disc = radius * radius - (qx * qx + qy * qy)
    root = jnp.sqrt(jnp.maximum(disc, 0.0))
    hit = (disc >= 0) & (root - b >= 0)
    return jnp.where(hit, jnp.maximum(-b - root, 0.0), jnp.inf)


def scan(layout: Layout, position_xy: jax.Array, yaw: jax.Array, config: LidarConfig | None = None,
         key: jax.Array | None = None) -> jax.Array:
    """Ranges (m) of one scan, shape (num_beams,), each in [0, range_m].

    Args:
      layout: the arena (one, unbatched; vmap for batches).
      position_xy: (2,) sensor position in the world frame, m.
      yaw: () heading of the body's forward axis, rad.
      config: beam count, field of view, range and the optional noise model.
      key: PRNG key for the noise model; without one the scan is noise-free even when
        `noise_std_m` or `dropout_prob` are set.
    """
    cfg = config or LidarConfig()
    # Beam directions: the fixed fan rotated by the heading (no per-beam sin/cos at run time).
    fan = beam_angles(cfg)
    cos_fan, sin_fan = jnp.cos(fan), jnp.sin(fan)
    cy, sy = jnp.cos(yaw), jnp.sin(yaw)
    dx = (cy * cos_fan - sy * sin_fan)[None, :]  # (1, N): primitives x beams
    dy = (sy * cos_fan + cy * sin_fan)[None, :]
    px, py = position_xy[0], position_xy[1]

    # Primitives run down the rows and beams along the rows: with the 417 beams as the minor
    # axis the kernels vectorize (on a CPU 5x faster than beams x primitives).
    def col(x):
        return x[:, None]

    t_wall = ray_box(px, py, dx, dy, col(layout.wall_center[:, 0]), col(layout.wall_center[:, 1]),
                     col(layout.wall_half[:, 0]), col(layout.wall_half[:, 1]),
                     col(layout.wall_yaw))  # (W, N)
    t_cyl = ray_circle(px, py, dx, dy, col(layout.cyl_center[:, 0]), col(layout.cyl_center[:, 1]),
                       col(layout.cyl_radius))  # (C, N)
    t_wall = jnp.where(col(layout.wall_valid), t_wall, jnp.inf)
    t_cyl = jnp.where(col(layout.cyl_valid), t_cyl, jnp.inf)
    ranges = jnp.minimum(jnp.min(t_wall, axis=0, initial=jnp.inf),
                         jnp.min(t_cyl, axis=0, initial=jnp.inf))
    ranges = jnp.minimum(ranges, cfg.range_m)
    if key is not None and (cfg.noise_std_m > 0 or cfg.dropout_prob > 0):
        k_noise, k_drop = jax.random.split(key)
        noisy = ranges + cfg.noise_std_m * jax.random.normal(k_noise, ranges.shape)
        ranges = jnp.where(ranges < cfg.range_m, jnp.clip(noisy, 0.0, cfg.range_m), ranges)
        dropped = jax.random.bernoulli(k_drop, cfg.dropout_prob, ranges.shape)
        ranges = jnp.where(dropped, cfg.range_m, ranges)
    return ranges


def utilization(ranges: jax.Array, config: LidarConfig | None = None) -> jax.Array:
    """Share of beams that return inside the range (the paper's "effective utilization")."""
    cfg = config or LidarConfig()
    return jnp.mean(ranges < cfg.range_m * (1 - 1e-6), axis=-1)
