"""Quaternions (w, x, y, z) as pure, jittable single-rotation functions (batch with `jax.vmap`).

A unit quaternion q rotates body vectors into the world (world z up, body x forward, y left,
z up: MuJoCo's convention). Used by the controller (`mjxnav.sim.control`), both physics backends
(`mjxnav.sim.quadrotor`), the environment and the renderer; it sits at the bottom of the import
graph and imports nothing of mjxnav.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def wrap_angle(a: jax.Array) -> jax.Array:
    """An angle (rad, any shape) wrapped into [-pi, pi]."""
    return jnp.arctan2(jnp.sin(a), jnp.cos(a))


def quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    """Hamilton product a * b of (4,) quaternions (w, x, y, z)."""
    aw, ax, ay, az = a[0], a[1], a[2], a[3]
    bw, bx, by, bz = b[0], b[1], b[2], b[3]
    return jnp.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ])


def quat_conj(q: jax.Array) -> jax.Array:
    """Conjugate of a (4,) quaternion: the inverse rotation of a unit quaternion."""
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], q.dtype)


def quat_normalize(q: jax.Array) -> jax.Array:
    """Unit (4,) quaternion; a zero or non-finite input gives the identity instead of NaN."""
    n = jnp.sqrt(jnp.sum(q * q))
    ok = jnp.isfinite(n) & (n > 1e-9)
    return jnp.where(ok, q / jnp.where(ok, n, 1.0), jnp.array([1.0, 0.0, 0.0, 0.0], q.dtype))


def quat_rotate(q: jax.Array, v: jax.Array) -> jax.Array:
    """Rotate a (3,) vector by a unit (4,) quaternion: body -> world for the attitude q."""
    w, u = q[0], q[1:]
    t = 2.0 * jnp.cross(u, v)
    return v + w * t + jnp.cross(u, t)


def quat_from_yaw(yaw_rad: jax.Array) -> jax.Array:
    """(4,) quaternion of a rotation by yaw_rad about the world z axis."""
    half = 0.5 * jnp.asarray(yaw_rad, jnp.float32)
    zero = jnp.zeros_like(half)
    return jnp.stack([jnp.cos(half), zero, zero, jnp.sin(half)])


def quat_yaw(q: jax.Array) -> jax.Array:
    """Heading (rad) of the body x axis of a (4,) quaternion, projected on the horizontal plane."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quat_integrate(quat: jax.Array, body_rates: jax.Array, dt: float) -> jax.Array:
    """Attitude (4,) after turning at body_rates (3,) rad/s for dt s: mjx math.quat_integrate,
    written out so the rigid backend rounds like MJX (same formula, same guard at zero)."""
    norm = jnp.sqrt(jnp.sum(body_rates * body_rates))
    is_zero = jnp.all(jnp.abs(body_rates) <= 1e-8)
    norm = jnp.where(is_zero, 0.0, norm)
    axis = body_rates / (norm + 1e-6 * (norm == 0.0))
    half = 0.5 * dt * norm
    turn = jnp.concatenate([jnp.cos(half)[None], axis * jnp.sin(half)])
    q = quat_mul(quat, turn)
    norm_q = jnp.sqrt(jnp.sum(q * q))
    return q / (norm_q + 1e-6 * (norm_q == 0.0))
