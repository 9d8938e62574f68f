"""The faster MJX paths (issue 40) are still MuJoCo: the trimmed model (`EnvConfig.mjx_trim`) and
every substep unroll (`EnvConfig.substep_unroll`) against C `mujoco.mj_step` on the full
prepared model, with fresh random inputs.

Physics alone: `physics_step` of the trimmed model under random rotor commands, as
`tests/test_quadrotor.py` checks the default model. The control period: `control_period` (the
cascade and 20 substeps, nested scans unrolled as configured) under random velocity commands,
against the NumPy cascade of `mjxnav.deploy.control_numpy` stepping C MuJoCo on the schedule of
`mjxnav.deploy.sim2sim` (each loop where substep % its period == 0)."""

import dataclasses

import jax
import mujoco
import numpy as np
import pytest
from helpers.seeds import fresh_rng
from test_quadrotor import _c_trajectory, _compare, _jax_trajectory

from mjxnav.config import ConfigError, EnvConfig
from mjxnav.deploy import control_numpy
from mjxnav.sim import quadrotor
from mjxnav.task.env import NavEnv

PERIODS = 10
"""Control periods (0.2 s) of each random command sequence."""
BATCH = 3


@pytest.fixture(scope="module")
def trimmed(mj_model):
    return quadrotor.Quadrotor(mj_model, EnvConfig(mjx_trim=True))


def test_trimmed_model_is_the_vehicle_alone(trimmed, quads):
    m = trimmed.mjx_model
    assert m.ngeom == 0 and m.ncam == 0 and m.nlight == 0 and not trimmed.arena_in_model
    for flag in (*quadrotor.MJX_DISABLED, *quadrotor.MJX_TRIMMED):
        assert m.opt.disableflags & int(flag)
    assert quads["mjx"].arena_in_model


def test_trimmed_physics_matches_c(trimmed, quads):
    rng, _ = fresh_rng()
    params = trimmed.params
    hover = np.asarray(params.hover_thrust_n())
    blocks = hover + rng.normal(0.0, 1.0, (BATCH, 40, 4))
    blocks[:, ::7] = rng.uniform(-1.0, float(params.f_max_n[0]) + 1.0, blocks[:, ::7].shape)
    commands = np.repeat(blocks, 10, axis=1).astype(np.float32)
    position = rng.uniform(-3.0, 3.0, (BATCH, 3)).astype(np.float32)
    yaw = rng.uniform(-np.pi, np.pi, BATCH).astype(np.float32)
    ours = _jax_trajectory(trimmed, position, yaw, commands)
    _compare(ours, _c_trajectory(quads["mjx"], position, yaw, commands), "trimmed mjx vs C")


def _c_control_periods(quad, position, yaw, commands):
    """Kinematics after each control period, C MuJoCo (float64) under the NumPy cascade."""
    m, g = quad.mj_model, control_numpy.gains_of(quad.gains)
    hover = np.asarray(quad.params.hover_thrust_n(), np.float64)
    n, periods = commands.shape[:2]
    datas = [mujoco.MjData(m) for _ in range(n)]
    for d, p, y in zip(datas, position, yaw):
        d.qpos[:3] = p
        d.qpos[3:7] = [np.cos(y / 2), 0.0, 0.0, np.sin(y / 2)]
        d.act[:] = hover
    ctrl = control_numpy.NumpyControllerState.create(g, yaw)
    out = {k: np.zeros((n, periods, size)) for k, size in
           (("position", 3), ("quat", 4), ("velocity", 3), ("body_rates", 3), ("rotor_thrust", 4))}
    qpos = np.stack([d.qpos for d in datas])
    qvel = np.stack([d.qvel for d in datas])
    for t in range(periods):
        command = commands[:, t].astype(np.float64)
        for k in range(quad.substeps):
            if k % g.velocity_period == 0:
                ctrl = control_numpy.velocity_stage(g, ctrl, qpos[:, :3], qvel[:, :3], command)
            if k % g.attitude_period == 0:
                ctrl = control_numpy.attitude_stage(g, ctrl, qpos[:, 3:7])
            if k % g.rate_period == 0:
                ctrl = control_numpy.rate_stage(g, ctrl, qvel[:, 3:6])
            for i, d in enumerate(datas):
                d.ctrl[:] = ctrl.rotor_cmd[i]
                mujoco.mj_step(m, d)
                qpos[i], qvel[i] = d.qpos, d.qvel
        for i, d in enumerate(datas):
            for key, value in (("position", d.qpos[:3]), ("quat", d.qpos[3:7]),
                               ("velocity", d.qvel[:3]), ("body_rates", d.qvel[3:6]),
                               ("rotor_thrust", d.act)):
                out[key][i, t] = value
    return out


def _jax_control_periods(quad, position, yaw, commands):
    def one(p, y, cmds):
        def body(carry, cmd):
            phys, ctrl = quad.control_period(*carry, cmd)
            return (phys, ctrl), quad.kinematics(phys)

        return jax.lax.scan(body, quad.init(p, y), cmds)[1]

    return jax.tree_util.tree_map(np.asarray, jax.jit(jax.vmap(one))(position, yaw, commands))


SLOW = pytest.mark.slow


@pytest.mark.parametrize("unroll, trim", [
    (2, True), pytest.param(4, False, marks=SLOW), pytest.param(1, False, marks=SLOW),
    pytest.param(20, False, marks=SLOW), pytest.param(4, True, marks=SLOW),
    pytest.param(8, True, marks=SLOW)])
def test_control_period_matches_c(mj_model, unroll, trim):
    """Every unroll (8 does not divide the 20 substeps' blocks evenly: a remainder iteration)
    and the trimmed model fly the cascade as C MuJoCo does."""
    quad = quadrotor.Quadrotor(mj_model, EnvConfig(substep_unroll=unroll, mjx_trim=trim))
    rng, _ = fresh_rng()
    position = rng.uniform(-3.0, 3.0, (BATCH, 3)).astype(np.float32)
    position[:, 2] = rng.uniform(0.8, 1.6, BATCH)
    yaw = rng.uniform(-np.pi, np.pi, BATCH).astype(np.float32)
    commands = rng.uniform(-3.0, 3.0, (BATCH, PERIODS, 2)).astype(np.float32)
    ours = _jax_control_periods(quad, position, yaw, commands)
    _compare(ours, _c_control_periods(quad, position, yaw, commands),
             f"control_period unroll={unroll} trim={trim} vs C")


@pytest.mark.slow
def test_trimmed_env_has_no_per_env_model():
    env = NavEnv(EnvConfig(scenario="6x6", mjx_trim=True, episode_steps=5))
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    assert env.physics_model(state.info["nav"].layout) is None
    state = jax.jit(env.step)(state, np.array([0.5, 0.0], np.float32))
    assert np.isfinite(np.asarray(state.obs)).all()


@pytest.mark.parametrize("value", [0, 21, 2.5, True])
def test_substep_unroll_range(value):
    with pytest.raises((ConfigError, ValueError), match="substep_unroll"):
        dataclasses.replace(EnvConfig(), substep_unroll=value)


def test_warp_needs_the_trimmed_model():
    with pytest.raises((ConfigError, ValueError), match="mjx_impl"):
        EnvConfig(mjx_impl="warp")
    EnvConfig(mjx_impl="warp", mjx_trim=True)


@pytest.mark.slow
def test_warp_control_period_matches_c(mj_model):
    """MuJoCo Warp (on the CPU here) flies the cascade as C MuJoCo does; skipped without
    warp-lang (the `cuda` extra)."""
    pytest.importorskip("warp")
    quad = quadrotor.Quadrotor(mj_model, EnvConfig(mjx_trim=True, mjx_impl="warp"))
    rng, _ = fresh_rng()
    position = rng.uniform(-3.0, 3.0, (BATCH, 3)).astype(np.float32)
    position[:, 2] = rng.uniform(0.8, 1.6, BATCH)
    yaw = rng.uniform(-np.pi, np.pi, BATCH).astype(np.float32)
    commands = rng.uniform(-3.0, 3.0, (BATCH, PERIODS, 2)).astype(np.float32)
    _compare(_jax_control_periods(quad, position, yaw, commands),
             _c_control_periods(quad, position, yaw, commands), "warp control_period vs C")


@pytest.mark.slow
def test_warp_env_step_matches_jax():
    """The full NavEnv.step with MuJoCo Warp (on the CPU here; jit + vmap + scan, auto-resets
    included) flies what the JAX implementation of the same trimmed model flies, which the tests
    above hold to C MuJoCo; skipped without warp-lang (the `cuda` extra)."""
    pytest.importorskip("warp")
    rng, seed = fresh_rng()
    base = EnvConfig(scenario="6x6", backend="mjx", mjx_trim=True, episode_steps=60)
    actions = jax.numpy.asarray(rng.uniform(-1.0, 1.0, (150, BATCH, 2)), jax.numpy.float32)
    keys = jax.random.split(jax.random.PRNGKey(seed), BATCH)
    flown = {}
    for impl in ("jax", "warp"):
        env = NavEnv(dataclasses.replace(base, mjx_impl=impl))

        def rollout(keys, actions, env=env):
            def body(state, action):
                state = jax.vmap(env.step)(state, action)
                return state, (env.vehicle.kinematics(state.pipeline_state).position, state.done)
            return jax.lax.scan(body, jax.vmap(env.reset)(keys), actions)[1]

        flown[impl] = jax.tree_util.tree_map(np.asarray, jax.jit(rollout)(keys, actions))
    (p_jax, d_jax), (p_warp, d_warp) = flown["jax"], flown["warp"]
    assert (d_jax.sum(axis=0) >= 1).all(), "every environment should have reset at least once"
    np.testing.assert_array_equal(d_warp, d_jax)
    np.testing.assert_allclose(p_warp, p_jax, atol=1e-5, err_msg=f"seed {seed}")
