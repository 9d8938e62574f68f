"""The NumPy cascade (mjxnav.deploy.control_numpy) against the JAX one (mjxnav.sim.control), stage by stage."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxnav.sim import control
from mjxnav.deploy import control_numpy
from mjxnav.config import ControlConfig
from mjxnav.sim.vehicle import VehicleParams


@pytest.fixture(scope="module")
def gains(mj_model):
    return control.Gains.create(ControlConfig(), VehicleParams.from_model(mj_model))


def as_numpy(state):
    return control_numpy.NumpyControllerState(
        **{k: np.asarray(v, np.float64) for k, v in vars(state).items()})


LOOSE = {"accel_sp": 5e-3, "rate_sp": 2e-3}
"""Where float32 rounding is amplified: at the collective-thrust limit the JAX tilt room
sqrt(max_accel^2 - tz^2) is float32 noise, up to 3e-3 m/s^2 where float64 has 0; and the yaw
share's arccos near 1 loses about 5e-4 rad in float32, times 2 att_p (13 rad/s per rad)."""


def close(np_state, jax_state, tol=1e-4):
    for name, value in vars(np_state).items():
        want = np.asarray(getattr(jax_state, name))
        np.testing.assert_allclose(value, want, atol=LOOSE.get(name, tol), rtol=tol, err_msg=name)


def test_every_stage_matches_the_jax_one(gains):
    """Random states, measurements and commands (saturating ones too), N at once."""
    g = control_numpy.gains_of(gains)
    n = 64
    rng = np.random.default_rng(0)
    yaw = rng.uniform(-np.pi, np.pi, n)
    jax_state = jax.vmap(lambda y: control.ControllerState.create(gains, y))(
        jnp.asarray(yaw, jnp.float32))
    close(control_numpy.NumpyControllerState.create(g, yaw), jax_state)
    stages = {
        "velocity": jax.jit(jax.vmap(lambda s, p, v, c: control.velocity_stage(gains, s, p, v, c))),
        "attitude": jax.jit(jax.vmap(lambda s, q: control.attitude_stage(gains, s, q))),
        "rate": jax.jit(jax.vmap(lambda s, w: control.rate_stage(gains, s, w))),
    }
    for _ in range(20):
        position = np.concatenate([rng.normal(0, 2, (n, 2)), rng.uniform(0.5, 1.5, (n, 1))], -1)
        velocity = rng.normal(0, 2, (n, 3))
        command = rng.uniform(-4, 4, (n, 2))
        quat = rng.normal(size=(n, 4)) * [3, 1, 1, 1]
        quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
        rates = rng.normal(0, 3, (n, 3))
        f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        # Each stage from the same state, so that rounding does not carry from one to the next.
        np_state = control_numpy.velocity_stage(g, as_numpy(jax_state), position, velocity, command)
        jax_state = stages["velocity"](jax_state, f32(position), f32(velocity), f32(command))
        close(np_state, jax_state)
        np_state = control_numpy.attitude_stage(g, as_numpy(jax_state), quat)
        jax_state = stages["attitude"](jax_state, f32(quat))
        close(np_state, jax_state)
        np_state = control_numpy.rate_stage(g, as_numpy(jax_state), rates)
        jax_state = stages["rate"](jax_state, f32(rates))
        close(np_state, jax_state)


def test_stages_keep_copies_of_the_measurements(gains):
    """A flight loop reads the state into one buffer per substep: the D terms must keep the
    values, not views of that buffer."""
    g = control_numpy.gains_of(gains)
    state = control_numpy.NumpyControllerState.create(g, np.zeros(2))
    qvel = np.ones((2, 6))
    state = control_numpy.velocity_stage(g, state, np.ones((2, 3)), qvel[:, :3], np.zeros((2, 2)))
    state = control_numpy.rate_stage(g, state, qvel[:, 3:6])
    qvel[:] = 7.0
    assert np.all(state.prev_velocity == 1.0) and np.all(state.prev_rates == 1.0)
