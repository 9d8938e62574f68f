"""Cascaded PX4-like multicopter controller as pure, jittable functions.

The cascade of the paper's Figure 2, with PX4's structure and default gains (docs/sources.md):

    velocity command (vx, vy) world, m/s
      -> velocity loop, 50 Hz: horizontal PI with D on the measured acceleration; altitude P
         -> vertical velocity setpoint (clipped to max_vz) -> vertical velocity PI
      -> desired acceleration, limited so the thrust vector tilts at most max_tilt_deg and the
         vertical component has priority
      -> desired attitude: body z along the thrust vector m (a + g z), yaw held
      -> attitude loop, 250 Hz: collective thrust m (a_z + g) / cos(tilt) at the current tilt;
         tilt-first quaternion error (PX4) -> body-rate setpoint (clipped to max_rate_dps)
      -> rate loop, 1 kHz: PID with D on the measured rate, in PX4's normalized torque units,
         converted to N m by per-axis torque scales derived from the rotor geometry
      -> quad-X mixer: pseudo-inverse of the 4x4 allocation matrix, rotors clipped to [0, f_max]

Each loop is a function `(gains, state, measurement..., setpoint) -> (state, output)` that a test
can call alone; a stage (`velocity_stage`, `attitude_stage`, `rate_stage`) is what runs when a
loop is due, and `mjxnav.sim.quadrotor` schedules the stages over its 1 ms physics substeps.
Everything is single-vehicle code: batch it with `jax.vmap`.

Frames and units: world z up, gravity -z; body x forward, y left, z up (MuJoCo's FLU, not PX4's
FRD: the equations are the same, the signs of the axes differ); quaternions (w, x, y, z) rotate
body vectors into the world; SI units throughout, rates in rad/s.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
from flax import struct

from mjxnav.config import ControlConfig, check_control_rates
from mjxnav.sim.rotations import (  # noqa: F401 (re-exported)
    quat_conj,
    quat_from_yaw,
    quat_mul,
    quat_normalize,
    quat_rotate,
    quat_yaw,
)

if TYPE_CHECKING:
    from mjxnav.sim.vehicle import VehicleParams

MAX_VELOCITY_CMD_MPS = 10.0
"""Velocity commands are clipped to +-this per axis (the paper commands at most 3 m/s); a bound
keeps the velocity error, hence the P term and the anti-windup, finite for any input."""

MIN_THRUST_FRACTION = 0.12
"""Least collective thrust, as a fraction of the 4 rotors' maximum (PX4 MPC_THR_MIN 0.12): the
vehicle never commands free fall, and the thrust vector keeps a positive vertical component."""

MAX_THRUST_FRACTION = 0.9
"""Most collective thrust, as a fraction of the maximum. The mixer only clips, so 10 % is left
as headroom for attitude torques (PX4 gets it from its desaturating allocator instead)."""

RATE_I_TAPER_RADPS = math.radians(400.0)
"""PX4's rate integrator gain shrinks as 1 - (error / 400 deg/s)^2 (RateControl.cpp): large
transient errors barely wind it up."""

SATURATION_TOL_NM = 1e-4
"""A torque axis counts as saturated when the clipped rotors miss its request by more than this."""


# ----------------------------------------------------------------------------- gains, state


@struct.dataclass
class Gains:
    """Controller gains and limits, derived once from a ControlConfig and the vehicle.

    Vectors of 3 are (x, y, z) world axes for the velocity loop and (roll, pitch, yaw) body
    axes for the attitude and rate loops. Loop periods are static: they shape the schedule.
    """

    vel_p: jax.Array  # (3,) m/s^2 per m/s
    vel_i: jax.Array  # (3,) m/s^2 per m
    vel_d: jax.Array  # (3,) m/s^2 per m/s^2, on the measured acceleration (z: 0)
    vel_i_limit: jax.Array  # (3,) m/s^2, clamp of each velocity integrator
    pos_p_z: jax.Array  # () m/s per m
    max_vz: jax.Array  # () m/s
    flight_height: jax.Array  # () m
    max_velocity_cmd: jax.Array  # () m/s, per axis
    tan_max_tilt: jax.Array  # () tangent of the thrust-vector tilt limit
    min_accel: jax.Array  # () m/s^2, least collective thrust / mass
    max_accel: jax.Array  # () m/s^2, most collective thrust / mass
    gravity: jax.Array  # () m/s^2, magnitude (gravity points down the world z axis)
    mass: jax.Array  # () kg
    att_p: jax.Array  # (3,) rad/s per rad
    yaw_weight: jax.Array  # () share of the yaw error mixed into the tilt-first setpoint
    att_p_mix: jax.Array  # (3,) rad/s per rad, applied to the mixed error (yaw: att_p / weight)
    max_rate: jax.Array  # (3,) rad/s
    rate_p: jax.Array  # (3,) normalized torque per rad/s
    rate_i: jax.Array  # (3,) normalized torque per rad
    rate_d: jax.Array  # (3,) normalized torque per rad/s^2
    rate_i_limit: jax.Array  # () normalized torque
    torque_scale: jax.Array  # (3,) N m per unit of normalized torque
    allocation: jax.Array  # (4, 4) (thrust N, torque N m x y z) = allocation @ rotor thrusts N
    mixer_matrix: jax.Array  # (4, 4) pseudo-inverse of allocation
    f_max: jax.Array  # (4,) N, per rotor
    timestep_s: float = struct.field(pytree_node=False)  # physics step
    velocity_period: int = struct.field(pytree_node=False)  # substeps between velocity updates
    attitude_period: int = struct.field(pytree_node=False)  # substeps between attitude updates
    rate_period: int = struct.field(pytree_node=False)  # substeps between rate updates

    @classmethod
    def create(cls, config: ControlConfig, params: VehicleParams) -> Gains:
        """Gains for `config` on the vehicle `params` (mjxnav.sim.quadrotor.VehicleParams).

        The torque scales follow PX4's normalization of the allocation (ControlAllocation-
        PseudoInverse::normalizeControlAllocationMatrix, rotor thrust as a fraction of f_max):
        one unit of roll or pitch torque spreads the rotors by an RMS of 1/sqrt(2) of full thrust
        on the weaker of the two axes, and the same N m is used for both, so roll and pitch
        respond alike; one unit of yaw drives the largest rotor share to full thrust. For the
        Iris geometry that is 2.60 N m (roll, pitch) and 1.70 N m (yaw) per unit.
        """
        check_control_rates(config, params.timestep_s)
        f32 = lambda x: jnp.asarray(x, jnp.float32)
        f_max = f32(params.f_max_n)
        allocation = params.allocation()
        mixer_matrix = jnp.linalg.pinv(allocation)
        # PX4 normalizes the pseudo-inverse in units of full rotor thrust.
        mix_frac = mixer_matrix / f_max[:, None]
        nonzero = jnp.sum(jnp.abs(mix_frac) > 1e-3 * jnp.max(jnp.abs(mix_frac)), axis=0)
        rms = jnp.sqrt(jnp.sum(mix_frac**2, axis=0) / (nonzero / 2.0))
        rp = jnp.maximum(rms[1], rms[2])
        yaw = jnp.max(jnp.abs(mix_frac[:, 3]))
        torque_scale = 1.0 / jnp.stack([rp, rp, yaw])

        # PX4 before MC_YAW_WEIGHT: weight = yaw P / roll P, and the yaw gain on the mixed error
        # is divided by it again, so a small yaw error still turns at att_p[2] per rad.
        yaw_weight = min(max(config.att_p[2] / max(config.att_p[0], 1e-9), 1e-4), 1.0)
        att_p = f32(config.att_p)
        gravity = jnp.linalg.norm(f32(params.gravity_mps2))
        mass = f32(params.mass_kg)
        thrust_total = jnp.sum(f_max)

        def period(rate_hz: float) -> int:
            return int(round(1.0 / (rate_hz * params.timestep_s)))

        return cls(
            vel_p=f32([config.vel_p_xy, config.vel_p_xy, config.vel_p_z]),
            vel_i=f32([config.vel_i_xy, config.vel_i_xy, config.vel_i_z]),
            vel_d=f32([config.vel_d_xy, config.vel_d_xy, 0.0]),
            vel_i_limit=f32([config.vel_i_limit_mps2, config.vel_i_limit_mps2,
                             config.vel_i_limit_z_mps2]),
            pos_p_z=f32(config.pos_p_z),
            max_vz=f32(config.max_vz_mps),
            flight_height=f32(config.flight_height_m),
            max_velocity_cmd=f32(MAX_VELOCITY_CMD_MPS),
            tan_max_tilt=f32(math.tan(math.radians(config.max_tilt_deg))),
            min_accel=MIN_THRUST_FRACTION * thrust_total / mass,
            max_accel=MAX_THRUST_FRACTION * thrust_total / mass,
            gravity=gravity,
            mass=mass,
            att_p=att_p,
            yaw_weight=f32(yaw_weight),
            att_p_mix=att_p * f32([1.0, 1.0, 1.0 / yaw_weight]),
            max_rate=f32([math.radians(r) for r in config.max_rate_dps]),
            rate_p=f32(config.rate_p),
            rate_i=f32(config.rate_i),
            rate_d=f32(config.rate_d),
            rate_i_limit=f32(config.rate_i_limit),
            torque_scale=torque_scale,
            allocation=allocation,
            mixer_matrix=mixer_matrix,
            f_max=f_max,
            timestep_s=float(params.timestep_s),
            velocity_period=period(config.velocity_rate_hz),
            attitude_period=period(config.attitude_rate_hz),
            rate_period=period(config.rate_rate_hz),
        )


@struct.dataclass
class ControllerState:
    """Everything the cascade remembers between calls: integrators, the previous measurements
    of its D terms, and each loop's held output (a slower loop's output is the setpoint of the
    next until it runs again)."""

    vel_integral: jax.Array  # (3,) m/s^2, velocity integrators x y z (their output)
    prev_velocity: jax.Array  # (3,) m/s world, at the last velocity-loop run
    accel_sp: jax.Array  # (3,) m/s^2 world, limited acceleration setpoint
    yaw_sp: jax.Array  # () rad, held heading
    attitude_sp: jax.Array  # (4,) quaternion (w, x, y, z)
    thrust_sp: jax.Array  # () N, collective
    rate_sp: jax.Array  # (3,) rad/s body
    rate_integral: jax.Array  # (3,) normalized torque, rate integrators
    prev_rates: jax.Array  # (3,) rad/s body, at the last rate-loop run
    torque_saturation: jax.Array  # (3,) -1, 0 or +1: sign of the torque the mixer last missed
    rotor_cmd: jax.Array  # (4,) N, held rotor thrust commands

    @classmethod
    def create(cls, gains: Gains, yaw_rad: jax.Array) -> ControllerState:
        """The state of a vehicle hovering at rest at heading yaw_rad: no integrator charge,
        the hover attitude and thrust held, rotor commands at hover thrust."""
        yaw = jnp.asarray(yaw_rad, jnp.float32)
        zeros3 = jnp.zeros(3, jnp.float32)
        attitude, thrust = acceleration_to_attitude(gains, zeros3, yaw)
        rotor_cmd, _ = mixer(gains, thrust, zeros3)
        return cls(
            vel_integral=zeros3,
            prev_velocity=zeros3,
            accel_sp=zeros3,
            yaw_sp=yaw,
            attitude_sp=attitude,
            thrust_sp=thrust,
            rate_sp=zeros3,
            rate_integral=zeros3,
            prev_rates=zeros3,
            torque_saturation=zeros3,
            rotor_cmd=rotor_cmd,
        )


# ----------------------------------------------------------------------------------- loops


def sanitize_velocity_cmd(gains: Gains, velocity_cmd: jax.Array) -> jax.Array:
    """A (2,) command with NaN/inf components replaced by 0 (stop) and each axis clipped to
    +-max_velocity_cmd m/s, so no input can reach the integrators as NaN or inf."""
    cmd = jnp.asarray(velocity_cmd, jnp.float32)
    cmd = jnp.where(jnp.isfinite(cmd), cmd, 0.0)
    return jnp.clip(cmd, -gains.max_velocity_cmd, gains.max_velocity_cmd)


def limit_acceleration(gains: Gains, accel: jax.Array) -> jax.Array:
    """The achievable acceleration (3,) m/s^2 nearest a request, vertical first.

    The thrust vector per unit mass t = a + g z must have a vertical component in
    [min_accel, max_accel]; its horizontal part is then shortened (direction kept) until the
    tilt is at most max_tilt and |t| at most max_accel.
    """
    tz = jnp.clip(accel[2] + gains.gravity, gains.min_accel, gains.max_accel)
    xy = accel[:2]
    norm_xy = jnp.sqrt(jnp.sum(xy * xy))
    room = jnp.sqrt(jnp.maximum(gains.max_accel**2 - tz**2, 0.0))
    limit = jnp.minimum(tz * gains.tan_max_tilt, room)
    scale = jnp.where(norm_xy > limit, limit / jnp.where(norm_xy > 0, norm_xy, 1.0), 1.0)
    return jnp.concatenate([xy * scale, (tz - gains.gravity)[None]])


def velocity_loop(gains: Gains, state: ControllerState, position: jax.Array, velocity: jax.Array,
                  velocity_cmd: jax.Array) -> tuple[ControllerState, jax.Array]:
    """One velocity-loop update (PX4 PositionControl::_velocityControl).

    Args:
      position: (3,) m world; only z is used, for the altitude hold at flight_height.
      velocity: (3,) m/s world, measured.
      velocity_cmd: (2,) m/s world horizontal setpoint, sanitized here.

    Returns the state with updated integrators and accel_sp, and the limited acceleration
    setpoint (3,) m/s^2. Anti-windup: the horizontal integrators use PX4's tracking scheme
    (the error is reduced by 2/P times the part of the request cut by the limits, Rundqwist
    1990); the vertical one stops while the thrust is saturated in the error's direction; all
    are clamped to vel_i_limit.
    """
    dt = gains.velocity_period * gains.timestep_s
    cmd = sanitize_velocity_cmd(gains, velocity_cmd)
    vz_sp = jnp.clip(gains.pos_p_z * (gains.flight_height - position[2]), -gains.max_vz,
                     gains.max_vz)
    error = jnp.concatenate([cmd, vz_sp[None]]) - velocity
    measured_accel = (velocity - state.prev_velocity) / dt
    request = gains.vel_p * error + state.vel_integral - gains.vel_d * measured_accel
    accel = limit_acceleration(gains, request)

    arw_gain = 2.0 / jnp.maximum(gains.vel_p[:2], 1e-6)
    error_xy = error[:2] - arw_gain * (request[:2] - accel[:2])
    tz = request[2] + gains.gravity
    z_stuck = (((tz >= gains.max_accel) & (error[2] >= 0))
               | ((tz <= gains.min_accel) & (error[2] <= 0)))
    error_z = jnp.where(z_stuck, 0.0, error[2])
    integral = state.vel_integral + gains.vel_i * jnp.concatenate([error_xy, error_z[None]]) * dt
    integral = jnp.clip(integral, -gains.vel_i_limit, gains.vel_i_limit)
    state = state.replace(vel_integral=integral, prev_velocity=velocity, accel_sp=accel)
    return state, accel


def acceleration_to_attitude(gains: Gains, accel_sp: jax.Array,
                             yaw_sp: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Attitude (4,) and collective thrust () N that produce the acceleration (3,) m/s^2.

    Body z goes along the thrust vector t = a + g z, the collective thrust is m |t|, and the
    heading is yaw_sp: the attitude is yaw, then pitch, then roll (ZYX), the construction of
    PX4's bodyzToAttitude (body x stays in the vertical plane of the heading). accel_sp should
    already be limited (`limit_acceleration`), which keeps t pointing up.
    """
    t = accel_sp + jnp.array([0.0, 0.0, 1.0]) * gains.gravity
    norm = jnp.sqrt(jnp.sum(t * t))
    z_body = t / jnp.maximum(norm, 1e-6)
    c, s = jnp.cos(yaw_sp), jnp.sin(yaw_sp)
    # The thrust direction in the heading frame (rotated by -yaw about z).
    zx = c * z_body[0] + s * z_body[1]
    zy = -s * z_body[0] + c * z_body[1]
    zz = z_body[2]
    pitch = jnp.arctan2(zx, zz)
    roll = jnp.arctan2(-zy, jnp.sqrt(zx * zx + zz * zz))
    zero = jnp.zeros_like(pitch)
    q_pitch = jnp.stack([jnp.cos(pitch / 2), zero, jnp.sin(pitch / 2), zero])
    q_roll = jnp.stack([jnp.cos(roll / 2), jnp.sin(roll / 2), zero, zero])
    attitude = quat_mul(quat_mul(quat_from_yaw(yaw_sp), q_pitch), q_roll)
    return attitude, gains.mass * norm


def collective_thrust(gains: Gains, accel_sp: jax.Array, quat: jax.Array) -> jax.Array:
    """Collective thrust () N that gives the requested vertical acceleration at the current tilt.

    m (a_z + g) / cos(tilt), with the tilt of the current body z: while the attitude catches up
    with its setpoint the vertical acceleration stays as requested, and at the setpoint this is
    m |a + g z|, the thrust of `acceleration_to_attitude`. The boost is capped at the tilt limit
    (beyond it, and upside down, the thrust no longer grows) and the result limited to the
    collective range.
    """
    tz = accel_sp[2] + gains.gravity
    cos_tilt = quat_rotate(quat_normalize(quat), jnp.array([0.0, 0.0, 1.0]))[2]
    cos_floor = 1.0 / jnp.sqrt(1.0 + gains.tan_max_tilt**2)
    accel = tz / jnp.maximum(cos_tilt, cos_floor)
    return gains.mass * jnp.clip(accel, gains.min_accel, gains.max_accel)


def attitude_loop(gains: Gains, state: ControllerState, quat: jax.Array,
                  attitude_sp: jax.Array) -> tuple[ControllerState, jax.Array]:
    """One attitude-loop update: body-rate setpoint (3,) rad/s from the attitude error.

    PX4's AttitudeControl::update, tilt first, so that a yaw error never holds back the tilt
    that accelerates the vehicle: the reduced setpoint is the current attitude turned by the
    shortest arc that brings body z onto the setpoint's body z, and only the share yaw_weight
    of the remaining rotation about body z is added back. The error rotation to this mixed
    setpoint, q_e = conj(q) * q_mix, taken the short way round, gives the rotation vector
    2 sign(w_e) (x_e, y_e, z_e) (to first order); rate_sp = att_p_mix * error, clipped to
    max_rate. Both quaternions (4,) are normalized safely.
    """
    q = quat_normalize(quat)
    q_sp = quat_normalize(attitude_sp)
    up = jnp.array([0.0, 0.0, 1.0])
    z_now, z_sp = quat_rotate(q, up), quat_rotate(q_sp, up)
    cos_arc = jnp.dot(z_now, z_sp)
    arc = quat_normalize(jnp.concatenate([(1.0 + cos_arc)[None], jnp.cross(z_now, z_sp)]))
    # Body z pointing opposite its setpoint has no unique shortest arc: use the full setpoint.
    q_red = jnp.where(cos_arc > -1.0 + 1e-5, quat_mul(arc, q), q_sp)
    q_yaw = quat_mul(quat_conj(q_red), q_sp)  # rotation about the common body z
    q_yaw = q_yaw * jnp.where(q_yaw[0] >= 0, 1.0, -1.0)
    w = gains.yaw_weight
    half_yaw_cos = jnp.cos(w * jnp.arccos(jnp.clip(q_yaw[0], -1.0, 1.0)))
    half_yaw_sin = jnp.sin(w * jnp.arcsin(jnp.clip(q_yaw[3], -1.0, 1.0)))
    q_mix = quat_mul(q_red, jnp.stack([half_yaw_cos, 0.0, 0.0, half_yaw_sin]))
    q_err = quat_mul(quat_conj(q), q_mix)
    sign = jnp.where(q_err[0] >= 0, 1.0, -1.0)
    rate_sp = jnp.clip(gains.att_p_mix * 2.0 * sign * q_err[1:], -gains.max_rate, gains.max_rate)
    return state.replace(rate_sp=rate_sp), rate_sp


def rate_loop(gains: Gains, state: ControllerState, body_rates: jax.Array,
              rate_sp: jax.Array) -> tuple[ControllerState, jax.Array]:
    """One rate-loop update (PX4 RateControl): torque (3,) N m from the body rates (3,) rad/s.

    u = P e + I - D dw/dt in normalized torque (D on the measurement, so setpoint steps do not
    kick), then torque = u * torque_scale. The integrators stop on an axis whose torque the
    mixer could not deliver in the error's direction, taper with large errors, and are clamped
    to rate_i_limit.
    """
    dt = gains.rate_period * gains.timestep_s
    error = rate_sp - body_rates
    rate_derivative = (body_rates - state.prev_rates) / dt
    u = gains.rate_p * error + state.rate_integral - gains.rate_d * rate_derivative

    sat = state.torque_saturation
    error_i = jnp.where(sat > 0, jnp.minimum(error, 0.0),
                        jnp.where(sat < 0, jnp.maximum(error, 0.0), error))
    taper = jnp.maximum(0.0, 1.0 - (error / RATE_I_TAPER_RADPS) ** 2)
    integral = state.rate_integral + taper * gains.rate_i * error_i * dt
    integral = jnp.clip(integral, -gains.rate_i_limit, gains.rate_i_limit)
    state = state.replace(rate_integral=integral, prev_rates=body_rates)
    return state, u * gains.torque_scale


def mixer(gains: Gains, thrust_n: jax.Array, torque_nm: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Rotor thrusts (4,) N for a collective thrust () N and body torque (3,) N m.

    The pseudo-inverse of the allocation matrix (built from the model's rotor positions and yaw
    coefficients) gives the exact rotor thrusts; each is then clipped to [0, f_max]. Also
    returns, per torque axis (3,), the sign of the torque that clipping failed to deliver
    (0 when delivered), which the rate loop's anti-windup reads.
    """
    wrench = jnp.concatenate([jnp.reshape(thrust_n, (1,)), torque_nm])
    rotor = jnp.clip(gains.mixer_matrix @ wrench, 0.0, gains.f_max)
    missed = wrench[1:] - (gains.allocation @ rotor)[1:]
    saturation = jnp.where(jnp.abs(missed) > SATURATION_TOL_NM, jnp.sign(missed), 0.0)
    return rotor, saturation


# ------------------------------------------------------------------------------ the stages


def velocity_stage(gains: Gains, state: ControllerState, position: jax.Array, velocity: jax.Array,
                   velocity_cmd: jax.Array) -> ControllerState:
    """What runs when the velocity loop is due: velocity_loop, then the attitude setpoint for its
    acceleration (the collective thrust follows in attitude_stage, at the tilt then reached).
    position, velocity (3,) world; velocity_cmd (2,)."""
    state, accel = velocity_loop(gains, state, position, velocity, velocity_cmd)
    attitude, _ = acceleration_to_attitude(gains, accel, state.yaw_sp)
    return state.replace(attitude_sp=attitude)


def attitude_stage(gains: Gains, state: ControllerState, quat: jax.Array) -> ControllerState:
    """What runs when the attitude loop is due: the collective thrust for the held acceleration
    at the current tilt (4,) quaternion, then attitude_loop toward the held attitude."""
    state = state.replace(thrust_sp=collective_thrust(gains, state.accel_sp, quat))
    return attitude_loop(gains, state, quat, state.attitude_sp)[0]


def rate_stage(gains: Gains, state: ControllerState, body_rates: jax.Array) -> ControllerState:
    """What runs when the rate loop is due: rate_loop toward the held rate setpoint, then the
    mixer; the rotor commands (4,) N land in state.rotor_cmd. body_rates (3,) rad/s."""
    state, torque = rate_loop(gains, state, body_rates, state.rate_sp)
    rotor, saturation = mixer(gains, state.thrust_sp, torque)
    return state.replace(rotor_cmd=rotor, torque_saturation=saturation)
