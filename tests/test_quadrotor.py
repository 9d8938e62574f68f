"""The vehicle: parameters read from the MJCF, the two physics backends against C MuJoCo, the
multi-rate schedule, and compile-once behaviour of the control period."""

import shutil

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from helpers.seeds import fresh_rng
from mjxnav.sim import control
from mjxnav.sim import quadrotor

STEPS = 800
"""Physics steps (0.8 s) of each random rotor-command sequence."""
BATCH = 4
"""Random sequences, stepped together under vmap."""
TOLERANCE = {"position": 1e-4, "quat": 1e-4, "velocity": 2e-4, "body_rates": 2e-4,
             "rotor_thrust": 1e-4}
"""Largest absolute difference allowed between backends over a sequence (m, -, m/s, rad/s, N).
float32 MJX and the rigid body stay within about 2e-5 of float64 C MuJoCo over 0.8-1 s of
tumbling at up to 4 rad/s; the bounds leave a factor of 5-10."""


@pytest.fixture(scope="module")
def random_case(quads):
    """Random start poses and rotor-command sequences (BATCH, STEPS, 4) N, fresh every run.

    Commands hold for 10 ms around hover thrust, with one block in seven drawn from
    [-1, f_max + 1] N so the ctrl clamping and the act limits are exercised too.
    """
    rng, _ = fresh_rng()
    params = quads["rigid"].params
    f_max = float(params.f_max_n[0])
    hover = np.asarray(params.hover_thrust_n())
    blocks = hover + rng.normal(0.0, 1.0, (BATCH, STEPS // 10, 4))
    wild = blocks[:, ::7]
    blocks[:, ::7] = rng.uniform(-1.0, f_max + 1.0, wild.shape)
    commands = np.repeat(blocks, 10, axis=1).astype(np.float32)
    position = rng.uniform(-3.0, 3.0, (BATCH, 3)).astype(np.float32)
    yaw = rng.uniform(-np.pi, np.pi, BATCH).astype(np.float32)
    return position, yaw, commands


def _jax_trajectory(quad, position, yaw, commands):
    """Kinematics (BATCH, STEPS, ...) after each physics step, batched with vmap."""

    def one(p, y, c):
        state, _ = quad.init(p, y)

        def body(s, u):
            s = quad.physics_step(s, u)
            return s, quad.kinematics(s)

        return jax.lax.scan(body, state, c)[1]

    return jax.tree_util.tree_map(np.asarray, jax.jit(jax.vmap(one))(position, yaw, commands))


def _c_trajectory(quad, position, yaw, commands):
    """The same with C mujoco.mj_step on the same (prepared) model, in float64."""
    m = quad.mj_model
    hover = np.asarray(quad.params.hover_thrust_n(), np.float64)
    out = {k: np.zeros(commands.shape[:2] + (n,)) for k, n in
           (("position", 3), ("quat", 4), ("velocity", 3), ("body_rates", 3), ("rotor_thrust", 4))}
    for b in range(commands.shape[0]):
        d = mujoco.MjData(m)
        d.qpos[:3] = position[b]
        d.qpos[3:7] = [np.cos(yaw[b] / 2), 0.0, 0.0, np.sin(yaw[b] / 2)]
        d.act[:] = hover
        for i, u in enumerate(commands[b]):
            d.ctrl[:] = u
            mujoco.mj_step(m, d)
            out["position"][b, i] = d.qpos[:3]
            out["quat"][b, i] = d.qpos[3:7]
            out["velocity"][b, i] = d.qvel[:3]
            out["body_rates"][b, i] = d.qvel[3:6]
            out["rotor_thrust"][b, i] = d.act
    return out


@pytest.fixture(scope="module")
def trajectories(quads, random_case):
    return {
        "mjx": _jax_trajectory(quads["mjx"], *random_case),
        "rigid": _jax_trajectory(quads["rigid"], *random_case),
        "c": _c_trajectory(quads["mjx"], *random_case),
    }


def _compare(a, b, label):
    for field, tol in TOLERANCE.items():
        x = a[field] if isinstance(a, dict) else getattr(a, field)
        y = b[field] if isinstance(b, dict) else getattr(b, field)
        err = np.max(np.abs(x - y))
        print(f"{label} {field}: max |diff| {err:.2e} (tolerance {tol:.0e})")
        assert err < tol, f"{label}: {field} differs by {err:.3g}"


def test_params_match_facts(quads):
    p = quads["rigid"].params
    np.testing.assert_allclose(p.mass_kg, 1.5)
    np.testing.assert_allclose(p.inertia_kgm2, [0.029125, 0.029125, 0.055225])
    np.testing.assert_allclose(np.abs(p.rotor_pos_m[:, :2]), [[0.13, 0.22]] * 4)
    # Quad-X: the rotors of a diagonal share a spin direction, and the two diagonals are opposed.
    diagonal = np.sign(p.rotor_pos_m[:, 0] * p.rotor_pos_m[:, 1])
    np.testing.assert_allclose(np.abs(p.yaw_coef_m), 0.06)
    assert np.all(np.sign(p.yaw_coef_m) == np.sign(p.yaw_coef_m[0]) * diagonal / diagonal[0])
    np.testing.assert_allclose(p.f_max_n, 5.84e-6 * 1100**2, rtol=1e-6)
    assert 0.0125 <= float(p.motor_tau_s[0]) <= 0.025
    np.testing.assert_allclose(p.gravity_mps2, [0.0, 0.0, -9.81])
    assert p.timestep_s == 0.001
    thrust_to_weight = float(np.sum(p.f_max_n) / (p.mass_kg * 9.81))
    assert 1.8 < thrust_to_weight < 2.0


def test_hover_thrust_is_weight_over_four(quads):
    np.testing.assert_allclose(quads["rigid"].params.hover_thrust_n(), 1.5 * 9.81 / 4, rtol=1e-6)


def test_model_file_and_override(mj_model, tmp_path, monkeypatch):
    assert quadrotor.quadrotor_xml_path().parent.name == "assets"
    assert mj_model.nmat >= 1  # mjx.ray needs a material
    vehicle = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, "quadrotor")
    geoms = np.flatnonzero(mj_model.geom_bodyid == vehicle)
    assert np.all(mj_model.geom_group[geoms] == 1)
    assert np.all(mj_model.geom_contype[geoms] == 0)
    assert np.all(mj_model.geom_conaffinity[geoms] == 0)
    assert mj_model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    shutil.copy(quadrotor.quadrotor_xml_path(), tmp_path / "quadrotor.xml")
    monkeypatch.setenv("MJXNAV_ASSETS", str(tmp_path))
    assert quadrotor.quadrotor_xml_path() == tmp_path / "quadrotor.xml"


def test_params_reject_offset_centre_of_mass():
    xml = quadrotor.quadrotor_xml_path().read_text().replace(
        '<inertial pos="0 0 0"', '<inertial pos="0.01 0 0"')
    with pytest.raises(ValueError, match="inertial pos"):
        quadrotor.VehicleParams.from_model(mujoco.MjModel.from_xml_string(xml))


def test_mjx_matches_c(trajectories):
    _compare(trajectories["mjx"], trajectories["c"], "mjx vs C")


def test_rigid_matches_mjx_and_c(trajectories):
    _compare(trajectories["rigid"], trajectories["mjx"], "rigid vs mjx")
    _compare(trajectories["rigid"], trajectories["c"], "rigid vs C")


def _single_scan_period(quad, state, ctrl_state, velocity_cmd):
    """Reference schedule: one scan of 1 ms substeps that runs every stage at every substep
    and keeps a loop's update only where substep % period == 0."""
    g = quad.gains

    def keep_if(pred, new, old):
        return jax.tree_util.tree_map(lambda a, b: jnp.where(pred, a, b), new, old)

    def substep(carry, i):
        phys, ctrl = carry
        kin = quad.kinematics(phys)
        updated = control.velocity_stage(g, ctrl, kin.position, kin.velocity, velocity_cmd)
        ctrl = keep_if(i % g.velocity_period == 0, updated, ctrl)
        ctrl = keep_if(i % g.attitude_period == 0, control.attitude_stage(g, ctrl, kin.quat), ctrl)
        ctrl = keep_if(i % g.rate_period == 0, control.rate_stage(g, ctrl, kin.body_rates), ctrl)
        return (quad.physics_step(phys, ctrl.rotor_cmd), ctrl), None

    return jax.lax.scan(substep, (state, ctrl_state), jnp.arange(quad.substeps))[0]


@pytest.mark.slow
def test_schedule_matches_single_scan_reference(quads):
    quad = quads["rigid"]
    rng = np.random.default_rng(0)
    commands = rng.uniform(-4.0, 4.0, (2, 10, 2)).astype(np.float32)

    def run(period_fn, cmds):
        def body(carry, cmd):
            carry = period_fn(quad, *carry, cmd)
            return carry, carry

        start = quad.init(jnp.array([0.0, 0.0, 0.8]), 0.4)
        return jax.lax.scan(body, start, cmds)[1]

    nested = jax.jit(jax.vmap(lambda c: run(lambda q, s, cs, u: q.control_period(s, cs, u), c)))
    reference = jax.jit(jax.vmap(lambda c: run(_single_scan_period, c)))
    for a, b in zip(jax.tree_util.tree_leaves(nested(commands)),
                    jax.tree_util.tree_leaves(reference(commands))):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def _weak_leaves(tree):
    return [jax.tree_util.keystr(k) for k, x in jax.tree_util.tree_leaves_with_path(tree)
            if getattr(x, "weak_type", False)]


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["mjx", "rigid"])
def test_control_period_compiles_once(quads, backend):
    """Two calls, the second on the first's outputs, share one compilation; the model is a
    traced argument, as when the environment passes its per-environment geometry."""
    quad = quads[backend]
    state, ctrl = quad.init(jnp.array([1.0, -1.0, 1.2]), 1.0)
    assert _weak_leaves((state, ctrl)) == []
    model = quad.mjx_model.tree_replace({"geom_pos": quad.mjx_model.geom_pos + 0.01})
    step = jax.jit(quad.control_period)
    cmd = jnp.array([1.0, -0.5])
    state, ctrl = step(state, ctrl, cmd, model)
    state, ctrl = step(state, ctrl, cmd, model)
    assert step._cache_size() == 1
    assert _weak_leaves((state, ctrl)) == []
    kin = quad.kinematics(state)
    assert np.all(np.isfinite(np.asarray(kin.position)))
    assert kin.velocity[0] > 0.0 and kin.velocity[1] < 0.0  # moving as told
