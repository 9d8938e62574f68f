"""A LiDAR velocity limiter for the flight stack, after PX4's Collision Prevention.

PX4 (docs.px4.io, "Collision Prevention") can sit between any velocity setpoint and the
multicopter's position controller: with the minimum distance CP_DIST set, the vehicle slows as
it nears an obstacle that a distance sensor sees and stops CP_DIST from it, while a setpoint
along or away from the obstacle passes. `limit_command` does this for the 2-D LiDAR of the
paper, on the world-frame velocity command that `NavEnv` (and the C MuJoCo loop of
`mjxnav.sim2sim`) hands to the cascaded controller, so a policy can be trained, evaluated and
flown with the same limiter (`EnvConfig.collision_prevention`, off by default; not in the
paper).

For beam i, pointing along the unit vector u_i (world frame: the beam's angle plus the vehicle's
estimated yaw) and reading r_i < range_m, the command c must satisfy

    u_i . c <= v_i = min(gain * d_i, sqrt(2 * accel * d_i)),
    d_i = max(r_i - dist_m - delay * max(u_i . v, 0), 0):

the speed toward the obstacle from which the vehicle, now flying at v and following a new
command only after about `delay` seconds (PX4's CP_DELAY), can still stop at dist_m (and zero
within it). A beam reading range_m saw nothing and a direction outside the field of view has no
data; neither limits the command (PX4's CP_GO_NO_DATA = 1). The command is first projected
onto the most violated constraint's boundary `iterations` times, which removes its excess
speed toward that obstacle and keeps the rest (the vehicle slides along a wall instead of
stopping, as PX4's guidance does within CP_GUIDE_ANG; not the least change that satisfies all
constraints, which would need a small quadratic program per step), then scaled by the largest
factor in [0, 1] that satisfies every constraint, which it then does to within SLACK_MPS (10
um/s, above float32 rounding): a component u_i . c <= 0 stays so under scaling. With the
defaults a vehicle commanded at 3 m/s straight at a wall stops short of it
(`tests/test_safety.py`).

Fixed-size array code with no branch on values, so it jits, vmaps and runs in NumPy alike
(`xp` is `jax.numpy` or `numpy`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mjxnav.config import CollisionPreventionConfig, LidarConfig

SLACK_MPS = 1e-5
"""How far (m/s) the projected command may exceed a limit before the final scaling acts on it.
A projection onto a limit leaves a float32 rounding residue (~1e-7 m/s) toward that beam; were
it scaled against, a limit of 0 (an obstacle within dist_m) would zero the whole command."""


def beam_directions(lidar: LidarConfig, yaw, xp: Any = np):
    """World-frame unit vectors (..., num_beams, 2) of the beams of a vehicle at `yaw` (...,)
    rad: beam i at yaw - fov/2 + i * fov / (num_beams - 1), as `LidarConfig.beam_angles`."""
    angle = xp.asarray(yaw)[..., None] + lidar.beam_angles()
    return xp.stack([xp.cos(angle), xp.sin(angle)], axis=-1)


def speed_limits(cfg: CollisionPreventionConfig, lidar: LidarConfig, ranges, closing=0.0,
                 xp: Any = np):
    """The most speed (m/s) the command may have toward each beam's obstacle, (..., beams);
    inf where the beam saw nothing (it reads the LiDAR's range). `closing` (..., beams) m/s is
    the vehicle's present speed toward each (negative: away), which it keeps for `delay_s`."""
    d = xp.maximum(ranges - cfg.dist_m - cfg.delay_s * xp.maximum(closing, 0.0), 0.0)
    limit = xp.minimum(cfg.gain_per_s * d, xp.sqrt(2.0 * cfg.accel_mps2 * d))
    return xp.where(ranges < lidar.range_m, limit, xp.inf)


def limit_command(cfg: CollisionPreventionConfig, lidar: LidarConfig, command, ranges, yaw,
                  velocity, xp: Any = np):
    """The velocity command (..., 2) m/s, world frame, limited by the scan `ranges`
    (..., num_beams) m of a vehicle at estimated `yaw` (...,) rad flying at horizontal
    `velocity` (..., 2) m/s, world frame (see the module docstring). The command itself when
    `cfg` is off."""
    if not cfg.enabled:
        return command
    directions = beam_directions(lidar, yaw, xp)  # (..., beams, 2)
    closing = xp.sum(directions * velocity[..., None, :], axis=-1)
    limits = speed_limits(cfg, lidar, ranges, closing, xp)  # (..., beams)
    for _ in range(cfg.iterations):  # a fixed, small count: unrolled at trace time
        excess = xp.sum(directions * command[..., None, :], axis=-1) - limits
        worst = xp.argmax(excess, axis=-1)[..., None]
        most = xp.take_along_axis(excess, worst, axis=-1)  # (..., 1)
        u = xp.take_along_axis(directions, worst[..., None], axis=-2)[..., 0, :]
        command = command - xp.maximum(most, 0.0) * u
    toward = xp.sum(directions * command[..., None, :], axis=-1)
    over = toward > limits + SLACK_MPS
    ratio = xp.where(over, limits / xp.where(over, toward, 1.0), xp.inf)
    return command * xp.clip(xp.min(ratio, axis=-1), 0.0, 1.0)[..., None]
