"""The cascade of `mjxnav.sim.control` in NumPy, batched over a leading axis: for loops with no JAX
(`mjxnav.sim2sim`, a companion computer).

The same equations, operation for operation, on arrays with a leading batch axis N (float64):
`velocity_stage`, `attitude_stage`, `rate_stage` and `ControllerState.create` mirror the JAX
stages of the same names, and `gains_of` turns a `control.Gains` (built once from the config and
the vehicle) into NumPy. `tests/test_control_numpy.py` checks each stage against the JAX one.
Frames, units and the schedule (which stage runs at which 1 ms substep) are those of
`mjxnav.sim.control` and `mjxnav.sim.quadrotor.Quadrotor.control_period`.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mjxnav.sim.control import RATE_I_TAPER_RADPS, SATURATION_TOL_NM

_UP = np.array([0.0, 0.0, 1.0])
_IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


@dataclasses.dataclass(frozen=True)
class NumpyGains:
    """`control.Gains` as NumPy arrays (same fields, same units); periods in substeps."""

    vel_p: np.ndarray
    vel_i: np.ndarray
    vel_d: np.ndarray
    vel_i_limit: np.ndarray
    pos_p_z: float
    max_vz: float
    flight_height: float
    max_velocity_cmd: float
    tan_max_tilt: float
    min_accel: float
    max_accel: float
    gravity: float
    mass: float
    att_p: np.ndarray
    yaw_weight: float
    att_p_mix: np.ndarray
    max_rate: np.ndarray
    rate_p: np.ndarray
    rate_i: np.ndarray
    rate_d: np.ndarray
    rate_i_limit: float
    torque_scale: np.ndarray
    allocation: np.ndarray
    mixer_matrix: np.ndarray
    f_max: np.ndarray
    timestep_s: float
    velocity_period: int
    attitude_period: int
    rate_period: int


def gains_of(gains) -> NumpyGains:
    """NumpyGains of a `control.Gains`."""
    values = {}
    for f in dataclasses.fields(NumpyGains):
        v = getattr(gains, f.name)
        if f.type == "int":
            values[f.name] = int(v)
        elif f.type == "float":
            values[f.name] = float(np.asarray(v))
        else:
            values[f.name] = np.asarray(v, np.float64)
    return NumpyGains(**values)


@dataclasses.dataclass(frozen=True)
class NumpyControllerState:
    """`control.ControllerState` for N vehicles: each field with a leading axis N."""

    vel_integral: np.ndarray  # (N, 3) m/s^2
    prev_velocity: np.ndarray  # (N, 3) m/s world
    accel_sp: np.ndarray  # (N, 3) m/s^2 world
    yaw_sp: np.ndarray  # (N,) rad
    attitude_sp: np.ndarray  # (N, 4)
    thrust_sp: np.ndarray  # (N,) N
    rate_sp: np.ndarray  # (N, 3) rad/s body
    rate_integral: np.ndarray  # (N, 3)
    prev_rates: np.ndarray  # (N, 3) rad/s body
    torque_saturation: np.ndarray  # (N, 3) -1, 0 or +1
    rotor_cmd: np.ndarray  # (N, 4) N

    @classmethod
    def create(cls, gains: NumpyGains, yaw_rad: np.ndarray) -> NumpyControllerState:
        """Hovering at rest at headings yaw_rad (N,) (`ControllerState.create`)."""
        yaw = np.asarray(yaw_rad, np.float64).reshape(-1)
        zeros3 = np.zeros((yaw.size, 3))
        attitude, thrust = acceleration_to_attitude(gains, zeros3, yaw)
        rotor, _ = mixer(gains, thrust, zeros3)
        return cls(vel_integral=zeros3, prev_velocity=zeros3, accel_sp=zeros3, yaw_sp=yaw,
                   attitude_sp=attitude, thrust_sp=thrust, rate_sp=zeros3, rate_integral=zeros3,
                   prev_rates=zeros3, torque_saturation=zeros3, rotor_cmd=rotor)


# ------------------------------------------------------------------------------ quaternions


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products of (..., 4) quaternions."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def quat_conj(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4); zero or non-finite ones become the identity."""
    n = np.sqrt(np.sum(q * q, axis=-1, keepdims=True))
    ok = np.isfinite(n) & (n > 1e-9)
    return np.where(ok, q / np.where(ok, n, 1.0), _IDENTITY)


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors (..., 3) by unit quaternions (..., 4)."""
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def quat_from_yaw(yaw: np.ndarray) -> np.ndarray:
    half = 0.5 * np.asarray(yaw, np.float64)
    zero = np.zeros_like(half)
    return np.stack([np.cos(half), zero, zero, np.sin(half)], axis=-1)


# ----------------------------------------------------------------------------------- loops


def quat_yaw(q: np.ndarray) -> np.ndarray:
    """Heading (rad) of the body x axis of quaternions (..., 4) (w, x, y, z), as `mjxnav.sim.rotations.quat_yaw`."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def limit_acceleration(g: NumpyGains, accel: np.ndarray) -> np.ndarray:
    """`control.limit_acceleration` for (N, 3)."""
    tz = np.clip(accel[:, 2] + g.gravity, g.min_accel, g.max_accel)
    xy = accel[:, :2]
    norm_xy = np.sqrt(np.sum(xy * xy, axis=-1))
    room = np.sqrt(np.maximum(g.max_accel**2 - tz**2, 0.0))
    limit = np.minimum(tz * g.tan_max_tilt, room)
    scale = np.where(norm_xy > limit, limit / np.where(norm_xy > 0, norm_xy, 1.0), 1.0)
    return np.concatenate([xy * scale[:, None], (tz - g.gravity)[:, None]], axis=-1)


def velocity_loop(g: NumpyGains, state: NumpyControllerState, position, velocity, velocity_cmd):
    """`control.velocity_loop`: position, velocity (N, 3), velocity_cmd (N, 2)."""
    dt = g.velocity_period * g.timestep_s
    cmd = np.clip(np.where(np.isfinite(velocity_cmd), velocity_cmd, 0.0), -g.max_velocity_cmd,
                  g.max_velocity_cmd)
    vz_sp = np.clip(g.pos_p_z * (g.flight_height - position[:, 2]), -g.max_vz, g.max_vz)
    error = np.concatenate([cmd, vz_sp[:, None]], axis=-1) - velocity
    measured_accel = (velocity - state.prev_velocity) / dt
    request = g.vel_p * error + state.vel_integral - g.vel_d * measured_accel
    accel = limit_acceleration(g, request)

    arw_gain = 2.0 / np.maximum(g.vel_p[:2], 1e-6)
    error_xy = error[:, :2] - arw_gain * (request[:, :2] - accel[:, :2])
    tz = request[:, 2] + g.gravity
    z_stuck = ((tz >= g.max_accel) & (error[:, 2] >= 0)) | ((tz <= g.min_accel) & (error[:, 2] <= 0))
    error_z = np.where(z_stuck, 0.0, error[:, 2])
    integral = state.vel_integral + g.vel_i * np.concatenate([error_xy, error_z[:, None]], -1) * dt
    integral = np.clip(integral, -g.vel_i_limit, g.vel_i_limit)
    # Copies: a caller's measurement buffer may change under a stored view.
    state = dataclasses.replace(state, vel_integral=integral, prev_velocity=np.array(velocity),
                                accel_sp=accel)
    return state, accel


def acceleration_to_attitude(g: NumpyGains, accel_sp: np.ndarray, yaw_sp: np.ndarray):
    """`control.acceleration_to_attitude`: attitudes (N, 4) and collective thrusts (N,) N."""
    t = accel_sp + _UP * g.gravity
    norm = np.sqrt(np.sum(t * t, axis=-1))
    z_body = t / np.maximum(norm, 1e-6)[:, None]
    c, s = np.cos(yaw_sp), np.sin(yaw_sp)
    zx = c * z_body[:, 0] + s * z_body[:, 1]
    zy = -s * z_body[:, 0] + c * z_body[:, 1]
    zz = z_body[:, 2]
    pitch = np.arctan2(zx, zz)
    roll = np.arctan2(-zy, np.sqrt(zx * zx + zz * zz))
    zero = np.zeros_like(pitch)
    q_pitch = np.stack([np.cos(pitch / 2), zero, np.sin(pitch / 2), zero], axis=-1)
    q_roll = np.stack([np.cos(roll / 2), np.sin(roll / 2), zero, zero], axis=-1)
    return quat_mul(quat_mul(quat_from_yaw(yaw_sp), q_pitch), q_roll), g.mass * norm


def collective_thrust(g: NumpyGains, accel_sp: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """`control.collective_thrust` (N,) N."""
    tz = accel_sp[:, 2] + g.gravity
    cos_tilt = quat_rotate(quat_normalize(quat), _UP)[:, 2]
    cos_floor = 1.0 / np.sqrt(1.0 + g.tan_max_tilt**2)
    return g.mass * np.clip(tz / np.maximum(cos_tilt, cos_floor), g.min_accel, g.max_accel)


def attitude_loop(g: NumpyGains, state: NumpyControllerState, quat, attitude_sp):
    """`control.attitude_loop`: body-rate setpoints (N, 3) rad/s, tilt first."""
    q = quat_normalize(quat)
    q_sp = quat_normalize(attitude_sp)
    z_now, z_sp = quat_rotate(q, _UP), quat_rotate(q_sp, _UP)
    cos_arc = np.sum(z_now * z_sp, axis=-1)
    arc = quat_normalize(np.concatenate([(1.0 + cos_arc)[:, None], np.cross(z_now, z_sp)], -1))
    q_red = np.where((cos_arc > -1.0 + 1e-5)[:, None], quat_mul(arc, q), q_sp)
    q_yaw = quat_mul(quat_conj(q_red), q_sp)
    q_yaw = q_yaw * np.where(q_yaw[:, :1] >= 0, 1.0, -1.0)
    w = g.yaw_weight
    half_cos = np.cos(w * np.arccos(np.clip(q_yaw[:, 0], -1.0, 1.0)))
    half_sin = np.sin(w * np.arcsin(np.clip(q_yaw[:, 3], -1.0, 1.0)))
    zero = np.zeros_like(half_cos)
    q_mix = quat_mul(q_red, np.stack([half_cos, zero, zero, half_sin], axis=-1))
    q_err = quat_mul(quat_conj(q), q_mix)
    sign = np.where(q_err[:, :1] >= 0, 1.0, -1.0)
    rate_sp = np.clip(g.att_p_mix * 2.0 * sign * q_err[:, 1:], -g.max_rate, g.max_rate)
    return dataclasses.replace(state, rate_sp=rate_sp), rate_sp


def rate_loop(g: NumpyGains, state: NumpyControllerState, body_rates, rate_sp):
    """`control.rate_loop`: torques (N, 3) N m from body rates (N, 3) rad/s."""
    dt = g.rate_period * g.timestep_s
    error = rate_sp - body_rates
    u = g.rate_p * error + state.rate_integral - g.rate_d * (body_rates - state.prev_rates) / dt
    sat = state.torque_saturation
    error_i = np.where(sat > 0, np.minimum(error, 0.0), np.where(sat < 0, np.maximum(error, 0.0), error))
    taper = np.maximum(0.0, 1.0 - (error / RATE_I_TAPER_RADPS) ** 2)
    integral = np.clip(state.rate_integral + taper * g.rate_i * error_i * dt, -g.rate_i_limit,
                       g.rate_i_limit)
    state = dataclasses.replace(state, rate_integral=integral, prev_rates=np.array(body_rates))
    return state, u * g.torque_scale


def mixer(g: NumpyGains, thrust_n: np.ndarray, torque_nm: np.ndarray):
    """`control.mixer`: rotor thrusts (N, 4) N and the torque saturation signs (N, 3)."""
    wrench = np.concatenate([np.reshape(thrust_n, (-1, 1)), torque_nm], axis=-1)
    rotor = np.clip(wrench @ g.mixer_matrix.T, 0.0, g.f_max)
    missed = wrench[:, 1:] - (rotor @ g.allocation.T)[:, 1:]
    return rotor, np.where(np.abs(missed) > SATURATION_TOL_NM, np.sign(missed), 0.0)


# ------------------------------------------------------------------------------ the stages


def velocity_stage(g: NumpyGains, state: NumpyControllerState, position, velocity, velocity_cmd):
    state, accel = velocity_loop(g, state, position, velocity, velocity_cmd)
    attitude, _ = acceleration_to_attitude(g, accel, state.yaw_sp)
    return dataclasses.replace(state, attitude_sp=attitude)


def attitude_stage(g: NumpyGains, state: NumpyControllerState, quat):
    state = dataclasses.replace(state, thrust_sp=collective_thrust(g, state.accel_sp, quat))
    return attitude_loop(g, state, quat, state.attitude_sp)[0]


def rate_stage(g: NumpyGains, state: NumpyControllerState, body_rates):
    state, torque = rate_loop(g, state, body_rates, state.rate_sp)
    rotor, saturation = mixer(g, state.thrust_sp, torque)
    return dataclasses.replace(state, rotor_cmd=rotor, torque_saturation=saturation)
