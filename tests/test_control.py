"""The cascaded controller: each loop alone on hand-checkable inputs, then closed-loop flights
on both physics backends (hover, velocity steps, tracking, saturated and NaN commands)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxnav.sim import control
from mjxnav.config import ControlConfig

G = 9.81
H = ControlConfig().flight_height_m


@pytest.fixture(scope="module")
def gains(quads):
    return quads["rigid"].gains


def _state(gains, yaw=0.0):
    return control.ControllerState.create(gains, jnp.float32(yaw))


def _tilt_deg(quat):
    """Angle between body z and world z, degrees; quat (..., 4)."""
    q = np.asarray(quat)
    cos = 1.0 - 2.0 * (q[..., 1] ** 2 + q[..., 2] ** 2)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


# ------------------------------------------------------------------------------ loops alone


def test_gains_follow_config_and_geometry(gains):
    cfg = ControlConfig()
    np.testing.assert_allclose(gains.vel_p, [cfg.vel_p_xy, cfg.vel_p_xy, cfg.vel_p_z])
    np.testing.assert_allclose(gains.max_rate, np.radians(cfg.max_rate_dps), rtol=1e-6)
    # PX4's normalization for the Iris geometry (docstring of Gains.create).
    np.testing.assert_allclose(gains.torque_scale, [2.598, 2.598, 1.696], atol=1e-3)
    assert (gains.velocity_period, gains.attitude_period, gains.rate_period) == (20, 4, 1)


def test_create_is_hover(gains):
    s = _state(gains, yaw=0.7)
    np.testing.assert_allclose(s.thrust_sp, 1.5 * G, rtol=1e-6)
    np.testing.assert_allclose(s.rotor_cmd, 1.5 * G / 4, rtol=1e-6)
    np.testing.assert_allclose(control.quat_yaw(s.attitude_sp), 0.7, atol=1e-6)
    np.testing.assert_allclose(_tilt_deg(s.attitude_sp), 0.0, atol=1e-3)


def test_velocity_loop_zero_error_gives_zero_accel(gains):
    s, accel = control.velocity_loop(gains, _state(gains), jnp.array([3.0, -2.0, H]),
                                     jnp.zeros(3), jnp.zeros(2))
    np.testing.assert_allclose(accel, 0.0, atol=1e-6)
    np.testing.assert_allclose(s.vel_integral, 0.0, atol=1e-9)


def test_velocity_loop_p_i_and_altitude(gains):
    cfg = ControlConfig()
    dt = 1.0 / cfg.velocity_rate_hz
    # 1 m/s of x error, 0.5 m below the flight height: P only on the first call (D sees no
    # change of velocity), and the integrators take one step.
    s, accel = control.velocity_loop(gains, _state(gains), jnp.array([0.0, 0.0, H - 0.5]),
                                     jnp.zeros(3), jnp.array([1.0, 0.0]))
    np.testing.assert_allclose(accel, [cfg.vel_p_xy, 0.0, cfg.vel_p_z * cfg.pos_p_z * 0.5],
                               rtol=1e-5)
    np.testing.assert_allclose(s.vel_integral, [cfg.vel_i_xy * dt, 0.0, cfg.vel_i_z * 0.5 * dt],
                               rtol=1e-5)
    # Far below: the climb rate setpoint is clipped to max_vz.
    _, accel = control.velocity_loop(gains, _state(gains), jnp.array([0.0, 0.0, H - 10.0]),
                                     jnp.zeros(3), jnp.zeros(2))
    np.testing.assert_allclose(accel[2], cfg.vel_p_z * cfg.max_vz_mps, rtol=1e-5)
    # D on the measured acceleration: a velocity gain since the last run reads as deceleration.
    s0 = _state(gains).replace(prev_velocity=jnp.array([-0.1, 0.0, 0.0]))
    _, accel = control.velocity_loop(gains, s0, jnp.array([0.0, 0.0, H]), jnp.zeros(3),
                                     jnp.zeros(2))
    np.testing.assert_allclose(accel[0], -cfg.vel_d_xy * 0.1 / dt, rtol=1e-5)


def test_tilt_limit_keeps_vertical_component(gains):
    tan = math.tan(math.radians(ControlConfig().max_tilt_deg))
    for request in ([100.0, 0.0, 0.0], [30.0, -40.0, 2.0], [0.0, 5.0, -3.0], [1e6, 1e6, -1e6]):
        a = np.asarray(control.limit_acceleration(gains, jnp.array(request)))
        tz = a[2] + G
        assert tz >= float(gains.min_accel) - 1e-5
        assert np.hypot(a[0], a[1]) <= tz * tan * (1 + 1e-5)
        assert np.linalg.norm([a[0], a[1], tz]) <= float(gains.max_accel) * (1 + 1e-5)
        if float(gains.min_accel) < request[2] + G < float(gains.max_accel):
            np.testing.assert_allclose(a[2], request[2], rtol=1e-5)  # vertical kept
        direction = np.asarray(request[:2]) / max(np.hypot(*request[:2]), 1e-9)
        np.testing.assert_allclose(a[:2], np.hypot(a[0], a[1]) * direction, atol=1e-4)
    # Within the limits, untouched.
    np.testing.assert_allclose(control.limit_acceleration(gains, jnp.array([1.0, -2.0, 0.5])),
                               [1.0, -2.0, 0.5], rtol=1e-6)


def test_acceleration_to_attitude(gains):
    for accel, yaw in (([0.0, 0.0, 0.0], 0.3), ([3.0, 0.0, 0.0], 0.0), ([2.0, -4.0, 1.0], 2.5)):
        a = jnp.array(accel)
        q, thrust = control.acceleration_to_attitude(gains, a, jnp.float32(yaw))
        t = np.asarray(a) + [0.0, 0.0, G]
        np.testing.assert_allclose(np.linalg.norm(q), 1.0, rtol=1e-6)
        np.testing.assert_allclose(control.quat_rotate(q, jnp.array([0.0, 0.0, 1.0])),
                                   t / np.linalg.norm(t), atol=1e-6)
        np.testing.assert_allclose(control.quat_yaw(q), yaw, atol=1e-5)
        np.testing.assert_allclose(thrust, 1.5 * np.linalg.norm(t), rtol=1e-6)


def test_collective_thrust_compensates_tilt(gains):
    level = control.quat_from_yaw(jnp.float32(0.0))
    np.testing.assert_allclose(control.collective_thrust(gains, jnp.zeros(3), level), 1.5 * G,
                               rtol=1e-6)
    tilted = jnp.array([math.cos(0.15), math.sin(0.15), 0.0, 0.0])  # 0.3 rad of roll
    np.testing.assert_allclose(control.collective_thrust(gains, jnp.zeros(3), tilted),
                               1.5 * G / math.cos(0.3), rtol=1e-5)


def test_attitude_loop(gains):
    cfg = ControlConfig()
    q = control.quat_from_yaw(jnp.float32(1.0))
    s, rate = control.attitude_loop(gains, _state(gains), q, q)
    np.testing.assert_allclose(rate, 0.0, atol=1e-6)
    # A small roll error about body x: rate = att_p * angle; the double cover gives the same.
    angle = 0.02
    q_sp = control.quat_mul(q, jnp.array([math.cos(angle / 2), math.sin(angle / 2), 0.0, 0.0]))
    _, rate = control.attitude_loop(gains, _state(gains), q, q_sp)
    np.testing.assert_allclose(rate, [cfg.att_p[0] * angle, 0.0, 0.0], rtol=1e-3, atol=1e-6)
    _, rate_neg = control.attitude_loop(gains, _state(gains), q, -q_sp)
    np.testing.assert_allclose(rate_neg, rate, atol=1e-6)
    # A small yaw error turns at the yaw gain, despite the tilt-first mixing.
    _, rate = control.attitude_loop(gains, _state(gains), q,
                                    control.quat_from_yaw(jnp.float32(1.01)))
    np.testing.assert_allclose(rate, [0.0, 0.0, cfg.att_p[2] * 0.01], rtol=1e-3, atol=1e-6)
    # A large yaw error is clipped to the rate limit; unnormalized inputs are fine.
    _, rate = control.attitude_loop(gains, _state(gains), 3.0 * q,
                                    control.quat_from_yaw(jnp.float32(2.5)))
    np.testing.assert_allclose(rate, [0.0, 0.0, math.radians(cfg.max_rate_dps[2])], atol=1e-5)
    _, rate = control.attitude_loop(gains, _state(gains), jnp.zeros(4), jnp.full(4, jnp.nan))
    assert np.all(np.isfinite(rate))


def test_rate_loop(gains):
    cfg = ControlConfig()
    w = jnp.array([0.3, -0.2, 0.1])
    s0 = _state(gains).replace(prev_rates=w)
    s, torque = control.rate_loop(gains, s0, w, w)
    np.testing.assert_allclose(torque, 0.0, atol=1e-7)
    s, torque = control.rate_loop(gains, s0, w, w + jnp.array([1.0, 0.0, 0.0]))
    np.testing.assert_allclose(torque[0], cfg.rate_p[0] * float(gains.torque_scale[0]), rtol=1e-5)
    assert s.rate_integral[0] > 0
    # D on the measurement: a rate increase since the last run opposes itself.
    _, torque = control.rate_loop(gains, s0.replace(prev_rates=jnp.zeros(3)), w, w)
    np.testing.assert_allclose(torque, -np.asarray(cfg.rate_d) * np.asarray(w) * 1000.0
                               * np.asarray(gains.torque_scale), rtol=1e-5)
    # The integrator does not wind further into a saturated axis, and is clamped.
    s_sat = s0.replace(torque_saturation=jnp.array([1.0, -1.0, 0.0]))
    s, _ = control.rate_loop(gains, s_sat, w, w + jnp.array([1.0, -1.0, 1.0]))
    np.testing.assert_allclose(s.rate_integral[:2], 0.0)
    assert s.rate_integral[2] > 0
    s_full = s0.replace(rate_integral=jnp.full(3, cfg.rate_i_limit))
    s, _ = control.rate_loop(gains, s_full, w, w + 1.0)
    np.testing.assert_allclose(s.rate_integral, cfg.rate_i_limit, rtol=1e-6)


def test_mixer(gains):
    hover, sat = control.mixer(gains, jnp.float32(1.5 * G), jnp.zeros(3))
    np.testing.assert_allclose(hover, 1.5 * G / 4, rtol=1e-6)
    np.testing.assert_allclose(sat, 0.0)
    # Unsaturated: the rotors deliver exactly the requested thrust and torques.
    wrench = np.array([16.0, 0.3, -0.2, 0.05])
    rotor, sat = control.mixer(gains, jnp.float32(wrench[0]), jnp.array(wrench[1:]))
    assert np.all((np.asarray(rotor) > 0) & (np.asarray(rotor) < np.asarray(gains.f_max)))
    np.testing.assert_allclose(gains.allocation @ rotor, wrench, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(sat, 0.0)
    # Saturated both ways: clipped to [0, f_max], and the missed torque reported by sign.
    rotor, sat = control.mixer(gains, jnp.float32(15.0), jnp.array([5.0, 0.0, 0.0]))
    assert np.min(rotor) == 0.0 and np.max(rotor) == pytest.approx(float(gains.f_max[0]))
    assert sat[0] == 1.0
    rotor, _ = control.mixer(gains, jnp.float32(1e4), jnp.zeros(3))
    np.testing.assert_allclose(rotor, gains.f_max)


def test_sanitize_velocity_cmd(gains):
    cmd = control.sanitize_velocity_cmd(gains, jnp.array([jnp.nan, jnp.inf]))
    np.testing.assert_allclose(cmd, 0.0)
    cmd = control.sanitize_velocity_cmd(gains, jnp.array([50.0, -1e30]))
    np.testing.assert_allclose(cmd, [control.MAX_VELOCITY_CMD_MPS, -control.MAX_VELOCITY_CMD_MPS])


# ------------------------------------------------------------------------------ closed loop

PERIODS = 500
"""Control periods (10 s) of every closed-loop flight."""
T = np.arange(1, PERIODS + 1) * 0.02  # time at the end of each period, s


def _scenarios():
    """name -> (start yaw rad, start altitude m, commands (PERIODS, 2) m/s world)."""
    t = T - 0.02  # a period's command starts at its beginning
    cmd = lambda x, y: np.tile(np.float32([x, y]), (PERIODS, 1))
    nan = cmd(np.nan, np.nan)
    nan[t >= 2.0] = [np.inf, -np.inf]
    nan[t >= 3.0] = [1.0, 0.0]
    saturated = cmd(50.0, 0.0)
    saturated[t >= 3.0] = 0.0
    return {
        "hover": (0.5, H, cmd(0.0, 0.0)),
        "climb": (0.0, H - 0.3, cmd(0.0, 0.0)),
        "step_x": (0.0, H, cmd(1.0, 0.0)),
        "step_oblique": (2.0, H, cmd(math.cos(2.0 + math.pi / 4), math.sin(2.0 + math.pi / 4))),
        "track_3mps": (1.0, H, cmd(3.0 * math.cos(1.0), 3.0 * math.sin(1.0))),  # straight ahead
        "track_3mps_oblique": (-1.0, H, cmd(0.0, 3.0)),  # 147 deg off the nose
        "saturated": (0.0, H, saturated),
        "nan_inf": (1.0, H, nan),
    }


YAW_BOUND_DEG = {"track_3mps_oblique": 5.0}
"""Heading error allowed per flight (default 2 deg). Starting a 3 m/s flight from hover tilts
the vehicle by 41 deg within 0.3 s; when the tilt axis is oblique to the body axes, holding the
forward axis on heading takes a body yaw rate of up to about 0.4 rad/s at once, and yaw is
the weak axis (rotor drag arm 0.06 m against 0.13-0.22 m for roll and pitch, PX4's low yaw
gains), so the heading lags by about 4 deg before it comes back. Raising the yaw attitude gain
to the roll gain still leaves 3 deg. A heading law that cancels the tilt's heading change with
the measured pitch rate, with a yaw-rate P of 1.5, met 2 deg here, but under the saturating
commands of test_random_aggressive_commands_keep_the_vehicle_flying it flipped the vehicle, so
PX4's law stays and this flight is allowed 5 deg (README: known limit)."""


def _fly(quad, yaws, altitudes, commands, model=None, model_axes=None):
    """Kinematics (B, PERIODS, ...) of each flight from hover at (0, 0, altitude), and per
    period whether every leaf of the physics and controller state was finite."""

    def one(yaw, z, cmds, m):
        start = quad.init(jnp.stack([0.0, 0.0, z]), yaw)

        def period(carry, cmd):
            state, ctrl = quad.control_period(*carry, cmd, m)
            finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in
                                        jax.tree_util.tree_leaves((state, ctrl))
                                        if jnp.issubdtype(x.dtype, jnp.floating)]))
            return (state, ctrl), (quad.kinematics(state), finite)

        return jax.lax.scan(period, start, cmds)[1]

    fly = jax.jit(jax.vmap(one, in_axes=(0, 0, 0, model_axes)))
    kin, finite = fly(jnp.asarray(yaws), jnp.asarray(altitudes), jnp.asarray(commands), model)
    return jax.tree_util.tree_map(np.asarray, kin), np.asarray(finite)


def _flights(quad, batched_model=False):
    scenarios = _scenarios()
    names = list(scenarios)
    yaws, altitudes, commands = (np.stack([np.float32(scenarios[n][k]) for n in names])
                                 for k in range(3))
    model, axes = None, None
    if batched_model:
        # Per-flight geometry, as the environment writes obstacles into each model.
        base = quad.mjx_model
        offsets = jnp.arange(len(names), dtype=jnp.float32)[:, None, None]
        model = base.tree_replace({"geom_pos": base.geom_pos[None] + offsets})
        axes = jax.tree_util.tree_map(lambda _: None, base).tree_replace({"geom_pos": 0})
    kin, finite = _fly(quad, yaws, altitudes, commands, model, axes)
    return {n: (jax.tree_util.tree_map(lambda x: x[i], kin), finite[i], commands[i], yaws[i])
            for i, n in enumerate(names)}


@pytest.fixture(scope="module")
def flights(quads):
    return {"rigid": _flights(quads["rigid"]), "mjx": _flights(quads["mjx"], batched_model=True)}


def _yaw_error_deg(quat, yaw0):
    """|heading - yaw0| in degrees, wrapped; quat (..., P, 4), yaw0 a scalar or (...,)."""
    yaw = np.asarray(control.quat_yaw(jnp.moveaxis(jnp.asarray(quat), -1, 0)))
    return np.degrees(np.abs(np.angle(np.exp(1j * (yaw - np.asarray(yaw0)[..., None])))))


def _step_figures(kin, cmd):
    """Overshoot %, 5 % settling time s, speed along the command after 1 s."""
    direction = cmd / np.linalg.norm(cmd)
    speed = kin.velocity[:, :2] @ direction / np.linalg.norm(cmd)
    outside = np.flatnonzero(np.abs(speed - 1.0) > 0.05)
    settle = T[outside[-1]] if outside.size else 0.0
    return 100.0 * (speed.max() - 1.0), settle, speed


@pytest.mark.parametrize("backend", ["rigid", "mjx"])
def test_every_flight_stays_finite_level_and_on_heading(flights, backend):
    for name, (kin, finite, _, yaw0) in flights[backend].items():
        assert finite.all(), f"{name}: non-finite state"
        yaw_err = _yaw_error_deg(kin.quat, yaw0).max()
        tilt = _tilt_deg(kin.quat).max()
        print(f"{backend} {name}: max yaw error {yaw_err:.4f} deg, max tilt {tilt:.1f} deg")
        assert yaw_err < YAW_BOUND_DEG.get(name, 2.0), name
        assert tilt < ControlConfig().max_tilt_deg + 5.0, name


@pytest.mark.parametrize("backend", ["rigid", "mjx"])
def test_hover_holds_altitude(flights, backend):
    kin = flights[backend]["hover"][0]
    alt_err = np.abs(kin.position[:, 2] - H).max()
    drift = np.linalg.norm(kin.position[:, :2], axis=1).max()
    print(f"{backend} hover: max altitude error {alt_err * 100:.3f} cm, drift {drift * 100:.3f} cm")
    assert alt_err < 0.05
    assert drift < 0.05


@pytest.mark.parametrize("backend", ["rigid", "mjx"])
def test_climb_to_flight_height(flights, backend):
    """From 0.3 m below the flight height: no overshoot past 5 cm, within 1 cm after 3.5 s."""
    z = flights[backend]["climb"][0].position[:, 2]
    below = np.flatnonzero(np.abs(z - H) > 0.01)
    settle = T[below[-1]] if below.size else 0.0
    print(f"{backend} climb 0.3 m: overshoot {(z.max() - H) * 100:.2f} cm, "
          f"1 cm settling {settle:.2f} s, final error {(z[-1] - H) * 100:.3f} cm")
    assert z.max() - H < 0.05
    assert settle <= 3.5


@pytest.mark.parametrize("backend", ["rigid", "mjx"])
@pytest.mark.parametrize("name", ["step_x", "step_oblique"])
def test_velocity_step_settles_within_1s(flights, backend, name):
    """0 -> 1 m/s: under 20 % overshoot, inside a 5 % band from 1 s on, level flight."""
    kin, _, cmd, _ = flights[backend][name]
    overshoot, settle, speed = _step_figures(kin, cmd[0])
    cross = kin.velocity[:, :2] @ (np.array([-cmd[0, 1], cmd[0, 0]]) / np.linalg.norm(cmd[0]))
    alt_err = np.abs(kin.position[:, 2] - H).max()
    print(f"{backend} {name}: overshoot {overshoot:.1f} %, 5 % settling {settle:.2f} s, "
          f"speed at 1 s {speed[49]:.3f}, final {speed[-1]:.3f}, max cross-track "
          f"{np.abs(cross).max():.4f} m/s, max altitude error {alt_err * 100:.2f} cm")
    assert overshoot < 20.0
    assert settle <= 1.0
    assert np.abs(cross).max() < 0.05
    assert alt_err < 0.05


@pytest.mark.parametrize("backend", ["rigid", "mjx"])
@pytest.mark.parametrize("name", ["track_3mps", "track_3mps_oblique"])
def test_3mps_is_tracked(flights, backend, name):
    kin, _, cmd, _ = flights[backend][name]
    overshoot, settle, _ = _step_figures(kin, cmd[0])
    error = np.linalg.norm(kin.velocity[:, :2] - cmd, axis=1)
    steady = error[T > 8.0].max()
    alt_err = np.abs(kin.position[:, 2] - H).max()
    print(f"{backend} {name}: overshoot {overshoot:.1f} %, 5 % settling {settle:.2f} s, "
          f"max error over the last 2 s {steady:.3f} m/s, "
          f"max altitude error {alt_err * 100:.2f} cm")
    assert steady < 0.06  # 2 % of the command
    assert settle <= 1.5
    assert alt_err < 0.05


@pytest.mark.parametrize("backend", ["rigid", "mjx"])
def test_saturated_command_is_bounded_and_recovers(flights, backend):
    """50 m/s for 3 s (clipped to MAX_VELOCITY_CMD_MPS, tilt-limited), then stop."""
    kin, _, _, _ = flights[backend]["saturated"]
    speed = np.linalg.norm(kin.velocity[:, :2], axis=1)
    alt_err = np.abs(kin.position[:, 2] - H)
    print(f"{backend} saturated: top speed {speed.max():.2f} m/s, max altitude error "
          f"{alt_err.max() * 100:.2f} cm, final speed {speed[-1]:.4f} m/s")
    assert speed.max() <= control.MAX_VELOCITY_CMD_MPS * 1.2
    assert alt_err.max() < 0.2
    assert speed[-1] < 0.05 and alt_err[-1] < 0.05


@pytest.mark.parametrize("backend", ["rigid", "mjx"])
def test_nan_and_inf_commands_hold_then_recover(flights, backend):
    """NaN for 2 s and +-inf for 1 s read as a stop; then a 1 m/s command is tracked."""
    kin, finite, _, _ = flights[backend]["nan_inf"]
    assert finite.all()
    speed = np.linalg.norm(kin.velocity[:, :2], axis=1)
    assert speed[T <= 3.0].max() < 1e-3
    np.testing.assert_allclose(kin.velocity[T > 5.0, 0], 1.0, atol=0.05)
    assert np.abs(kin.position[:, 2] - H).max() < 0.05


def test_backends_fly_the_same(flights):
    for name in flights["rigid"]:
        a, b = flights["rigid"][name][0], flights["mjx"][name][0]
        err = np.abs(a.position - b.position).max()
        print(f"rigid vs mjx {name}: max position difference {err:.2e} m over 10 s")
        assert err < 1e-3, name


def _stress_commands(rng, flights, periods):
    """(flights, periods, 2) m/s: half the flights jump to a fresh uniform command in
    [-3, 3]^2 m/s after every 1-11 periods (saturating the vehicle over and over); the other half
    are what an exploring policy sends, a mean command that changes every second plus N(0, 0.5)
    m/s noise every period."""
    half = flights // 2
    jumps = np.zeros((half, periods, 2), np.float32)
    for b in range(half):
        t = 0
        while t < periods:
            hold = int(rng.integers(1, 12))
            jumps[b, t:t + hold] = rng.uniform(-3.0, 3.0, 2)
            t += hold
    mean = np.repeat(rng.uniform(-2.0, 2.0, (flights - half, periods // 50 + 1, 2)), 50, axis=1)
    noisy = np.clip(mean[:, :periods] + 0.5 * rng.standard_normal((flights - half, periods, 2)),
                    -3.0, 3.0)
    return np.concatenate([jumps, noisy.astype(np.float32)])


def test_random_aggressive_commands_keep_the_vehicle_flying(quads, fresh_seed):
    """Fresh random command sequences each run (rigid backend, 64 flights of 6 s from hover at
    random headings): everything stays finite, altitude within 20 cm (measured: up to 10 cm),
    tilt within 10 deg of the limit (up to 49 deg). The heading is only bounded loosely: under
    commands that keep the rotors saturated, PX4's tilt-first law gives yaw the leftover
    authority, and it drifts (printed)."""
    quad = quads["rigid"]
    rng = np.random.default_rng(fresh_seed)
    flights, periods = 64, 300
    commands = _stress_commands(rng, flights, periods)
    yaws = rng.uniform(-np.pi, np.pi, flights).astype(np.float32)
    kin, finite = _fly(quad, yaws, np.full(flights, H, np.float32), commands)
    assert finite.all()
    altitude_error = np.abs(kin.position[..., 2] - H).max(axis=1)
    tilt = _tilt_deg(kin.quat).max(axis=1)
    yaw_err = _yaw_error_deg(kin.quat, yaws).max(axis=1)
    for name, part in (("jumps", slice(0, flights // 2)), ("exploring", slice(flights // 2, None))):
        print(f"{name}: max altitude error {100 * altitude_error[part].max():.1f} cm, max tilt "
              f"{tilt[part].max():.1f} deg, heading drift max {yaw_err[part].max():.1f} deg, "
              f"median of the flights' max {np.median(yaw_err[part]):.1f} deg")
    assert altitude_error.max() < 0.2
    # The thrust vector's limit is 45 deg; the body overshoots it by up to about 4 deg here.
    assert tilt.max() < ControlConfig().max_tilt_deg + 10.0
    assert yaw_err.max() < 60.0
