"""The quadrotor: parameters read from its MJCF, two physics backends, the substep loop.

`VehicleParams.from_model` reads mass, inertia, rotor geometry, thrust limits and motor lag
from a compiled `mujoco.MjModel` by name (assets/quadrotor.xml is the single source of truth;
the model may also hold an arena). `Quadrotor(mj_model, env_config)` picks the physics backend
once (build-time choice of pipelines):

- "mjx": `mujoco.mjx.step`, the reference; the state is an `mjx.Data`.
- "rigid": a hand-written free rigid body that repeats MJX's semi-implicit Euler step for this
  contact-free vehicle operation for operation; the state is a small `RigidState`.

`Quadrotor.control_period` advances one policy period of 1 ms substeps, each running the
controller loops that are due (mjxnav.sim.control: velocity 50 Hz, attitude 250 Hz, rate 1 kHz) and
one physics step. All of it is single-vehicle code; batch it with `jax.vmap`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx
from mujoco.mjx.warp import types as warp_types  # MJX's own table; warp-lang itself not needed

from mjxnav.config import EnvConfig
from mjxnav.sim import control, rotations
from mjxnav.sim.vehicle import (  # noqa: F401 (re-exported: the vehicle's model and parameters)
    MJX_DISABLED,
    MJX_TRIMMED,
    VEHICLE_BODY,
    VehicleParams,
    _vehicle_ids,
    load_model,
    prepare_model,
    quadrotor_xml_path,
    trimmed_model,
)


@struct.dataclass
class Disturbance:
    """How one vehicle departs from its model during a control period (domain randomization,
    `mjxnav.task.randomize`). The controller keeps the modelled values; only the physics and the
    velocity the controller measures change. Both backends honour every field: "rigid" in
    `rigid_step`, "mjx" through the per-environment model (`body_mass`, `actuator_gainprm`,
    `actuator_dynprm`) and `xfrc_applied`."""

    mass_scale: jax.Array  # () actual mass / modelled mass
    thrust_scale: jax.Array  # () actual thrust (and drag moment) per unit of motor command
    motor_tau_scale: jax.Array  # () actual motor time constant / modelled
    force_n: jax.Array  # (3,) N world, external force at the centre of mass (wind)
    velocity_error_mps: jax.Array  # (3,) m/s world, error of the velocity the controller reads


# ------------------------------------------------------------------------------ rigid body


@struct.dataclass
class RigidState:
    """State of the hand-written rigid-body backend (MJX's qpos, qvel and act for the vehicle)."""

    position: jax.Array  # (3,) m world, of the centre of mass
    quat: jax.Array  # (4,) attitude (w, x, y, z), body -> world
    velocity: jax.Array  # (3,) m/s world
    body_rates: jax.Array  # (3,) rad/s body frame
    rotor_thrust: jax.Array  # (4,) N, the motors' actual thrust (the filter's act)


@struct.dataclass
class Kinematics:
    """What either backend's state says about the vehicle, in the same units and frames."""

    position: jax.Array  # (3,) m world
    quat: jax.Array  # (4,) attitude (w, x, y, z), body -> world
    velocity: jax.Array  # (3,) m/s world
    body_rates: jax.Array  # (3,) rad/s body frame
    rotor_thrust: jax.Array  # (4,) N actual rotor thrust


def rigid_step(params: VehicleParams, state: RigidState, rotor_cmd: jax.Array,
               disturbance: Disturbance | None = None) -> RigidState:
    """One physics step of dt = params.timestep_s with rotor thrust commands (4,) N.

    Mirrors mjx.step (forward.py) for this model: forces come from the current rotor thrust
    (act), the body torque is sum r x T z + c T z, the bias is gravity plus w x I w, velocities
    advance first and positions use the new ones (semi-implicit Euler), the attitude turns by
    the new body rates (rotations.quat_integrate), and the motors follow the clamped command exactly:
    act += (ctrl - act)(1 - exp(-dt / tau)), clipped to [0, f_max].

    A `disturbance` scales the mass and the motor time constant, scales the force and moments
    of the motors' state (MJX's actuator gain) and adds an external force; None is the model.
    """
    dt = params.timestep_s
    thrust = state.rotor_thrust
    r = params.rotor_pos_m
    if disturbance is not None:
        params = params.replace(mass_kg=params.mass_kg * disturbance.mass_scale,
                                motor_tau_s=params.motor_tau_s * disturbance.motor_tau_scale)
        thrust = thrust * disturbance.thrust_scale
    force_world = rotations.quat_rotate(state.quat, jnp.stack([0.0, 0.0, jnp.sum(thrust)]))
    if disturbance is not None:
        force_world = force_world + disturbance.force_n
    torque = jnp.stack([r[:, 1] @ thrust, -(r[:, 0] @ thrust), params.yaw_coef_m @ thrust])
    w = state.body_rates
    inertia = params.inertia_kgm2
    accel = force_world / params.mass_kg + params.gravity_mps2
    ang_accel = (torque - jnp.cross(w, inertia * w)) / inertia

    velocity = state.velocity + dt * accel
    body_rates = w + dt * ang_accel
    ctrl = jnp.clip(rotor_cmd, 0.0, params.f_max_n)
    tau = params.motor_tau_s
    act = state.rotor_thrust
    act_dot = (ctrl - act) / tau
    rotor_thrust = act + act_dot * tau * (1.0 - jnp.exp(-dt / tau))
    rotor_thrust = jnp.clip(rotor_thrust, 0.0, params.f_max_n)
    return RigidState(
        position=state.position + dt * velocity,
        quat=rotations.quat_integrate(state.quat, body_rates, dt),
        velocity=velocity,
        body_rates=body_rates,
        rotor_thrust=rotor_thrust,
    )


# -------------------------------------------------------------------------------- vehicle


def _uncommitted(tree):
    """The tree with its arrays copied to uncommitted ones (on the default device).

    put_model and make_data commit their arrays to a device; what init and the caller build
    is not. jit keys its cache on commitment and commits the outputs of a call with any
    committed input, so a state born uncommitted would compile control_period a second time
    when its own outputs come back. Handing out only uncommitted arrays keeps one compilation.
    """
    return jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x)), tree)


def _repeat(block, count: int, carry, unroll: int = 1):
    """Apply block to carry count times: a lax.scan unrolling `unroll` blocks per iteration
    (clipped to [1, count]), or one plain call when count is 1."""
    if count == 1:
        return block(carry)
    return jax.lax.scan(lambda c, _: (block(c), None), carry, None, length=count,
                        unroll=max(1, min(count, unroll)))[0]


def _warp_shared_leaves(data: mjx.Data) -> frozenset[str]:
    """The key paths (`jax.tree_util.keystr`) of the leaves of a MuJoCo Warp Data that every
    world shares: those MJX's Warp marshalling marks unbatched
    (`mujoco.mjx.warp.types._BATCH_DIM["Data"]`, private to mujoco-mjx 3.17.0, which
    pyproject.toml pins)."""
    batched = warp_types._BATCH_DIM["Data"]
    shared = set()
    for path, _ in jax.tree_util.tree_leaves_with_path(data):
        name = jax.tree_util.keystr(path).replace("._impl.", ".").lstrip(".")
        if batched.get(name) is False:
            shared.add(jax.tree_util.keystr(path))
    return frozenset(shared)


class Quadrotor:
    """The vehicle with its controller and physics backend, built once from a compiled model.

    Attributes:
      backend: "mjx" or "rigid" (env_config.backend), fixed at build time.
      params: VehicleParams read from the model.
      hover_thrust_n: (4,) rotor thrusts that hold the vehicle still, N.
      gains: control.Gains from env_config.control and params.
      mj_model: the model with MJX_DISABLED applied (a copy; the caller's is not changed).
      mjx_model: mjx.put_model of the model MJX steps: mj_model, or with env_config.mjx_trim
        the vehicle alone (`vehicle.trimmed_model`). A per-environment model passed to
        control_period should be derived from it (e.g.
        `mjx_model.tree_replace({"geom_pos": ...})`).
      arena_in_model: whether mjx_model holds the arena's geoms (False when trimmed: there is
        nothing to write a layout into, and NavEnv.physics_model is None).
      substeps: physics steps per control period.
      unroll: physics steps unrolled per iteration of the substep loop (env_config.substep_unroll).

    The physics state is an `mjx.Data` ("mjx") or a `RigidState` ("rigid"); `kinematics(state)`
    reads either the same way. The methods are pure functions of their arguments: jit and vmap
    them (the model constants are closed over).
    """

    def __init__(self, mj_model: mujoco.MjModel, env_config: EnvConfig):
        if not np.isclose(mj_model.opt.timestep, env_config.physics_dt_s, rtol=1e-9, atol=0):
            raise ValueError(f"env.physics_dt_s={env_config.physics_dt_s} must equal the model "
                             f"timestep {mj_model.opt.timestep}")
        self.backend = env_config.backend
        self.substeps = env_config.substeps
        self.unroll = env_config.substep_unroll
        self.mj_model = prepare_model(mj_model)
        trim = env_config.mjx_trim and self.backend == "mjx"
        self.arena_in_model = not trim
        physics = trimmed_model(self.mj_model) if trim else self.mj_model
        self.params = VehicleParams.from_model(self.mj_model)
        # Computed once here: init runs at every auto-reset and should not redo the pinv.
        self.hover_thrust_n = np.asarray(self.params.hover_thrust_n(), np.float32)
        self.gains = g = control.Gains.create(env_config.control, self.params)
        if (g.attitude_period % g.rate_period or g.velocity_period % g.attitude_period
                or self.substeps % g.velocity_period):
            raise ValueError("each loop's period must divide the next slower one's (rate | "
                             "attitude | velocity | control period); got "
                             f"{g.rate_period}, {g.attitude_period}, {g.velocity_period}, "
                             f"{self.substeps} physics steps")
        self._body, joint, actuators = _vehicle_ids(physics, VEHICLE_BODY)
        self._qpos = int(physics.jnt_qposadr[joint])
        self._dof = int(physics.jnt_dofadr[joint])
        self._ctrl = actuators
        self._act = physics.actuator_actadr[actuators]
        impl = env_config.mjx_impl if self.backend == "mjx" else "jax"
        self.mjx_model = _uncommitted(mjx.put_model(physics, impl=impl))
        self._warp_shared = None
        match self.backend:
            case "mjx":
                self._data0 = _uncommitted(mjx.make_data(physics, impl=impl))
                if impl == "warp":
                    self._warp_shared = _warp_shared_leaves(self._data0)
                self._make_state, self._read, self._step = (
                    self._mjx_state, self._mjx_kinematics, self._mjx_step)
            case "rigid":
                if self.mj_model.opt.integrator != mujoco.mjtIntegrator.mjINT_EULER:
                    raise ValueError("the rigid backend reproduces the Euler integrator only")
                self._make_state, self._read, self._step = (
                    self._rigid_state, self._rigid_kinematics, self._rigid_step)

    # Backends: state construction, read-out and one physics step of each.

    def _rigid_state(self, position, quat, rotor_thrust, velocity) -> RigidState:
        zeros3 = jnp.zeros(3, jnp.float32)
        return RigidState(position=position, quat=quat, velocity=velocity, body_rates=zeros3,
                          rotor_thrust=rotor_thrust)

    def _mjx_state(self, position, quat, rotor_thrust, velocity) -> mjx.Data:
        d, q, v = self._data0, self._qpos, self._dof
        # Every leaf keeps its strong float32 type: a weak-typed time would recompile jit.
        return d.replace(
            qpos=d.qpos.at[q:q + 3].set(position).at[q + 3:q + 7].set(quat),
            qvel=d.qvel.at[v:v + 6].set(0.0).at[v:v + 3].set(velocity),
            act=d.act.at[self._act].set(rotor_thrust),
            ctrl=d.ctrl.at[self._ctrl].set(rotor_thrust),
            time=jnp.zeros((), jnp.float32),
        )

    def _rigid_kinematics(self, state: RigidState) -> Kinematics:
        return Kinematics(position=state.position, quat=state.quat, velocity=state.velocity,
                          body_rates=state.body_rates, rotor_thrust=state.rotor_thrust)

    def _mjx_kinematics(self, state: mjx.Data) -> Kinematics:
        q, v = self._qpos, self._dof
        return Kinematics(position=state.qpos[q:q + 3], quat=state.qpos[q + 3:q + 7],
                          velocity=state.qvel[v:v + 3], body_rates=state.qvel[v + 3:v + 6],
                          rotor_thrust=state.act[self._act])

    def _rigid_step(self, state: RigidState, rotor_cmd, model, disturbance) -> RigidState:
        return rigid_step(self.params, state, rotor_cmd, disturbance)

    def _mjx_step(self, state: mjx.Data, rotor_cmd, model, disturbance) -> mjx.Data:
        # A disturbance is already in `model` and the Data's xfrc_applied (`_disturb_mjx`).
        state = state.replace(ctrl=state.ctrl.at[self._ctrl].set(rotor_cmd))
        return mjx.step(self.mjx_model if model is None else model, state)

    def _disturb_mjx(self, state: mjx.Data, model: mjx.Model | None, d: Disturbance):
        """The per-environment model and Data that carry a Disturbance in MJX."""
        model = self.mjx_model if model is None else model
        b, act = self._body, self._ctrl
        model = model.tree_replace({
            "body_mass": model.body_mass.at[b].multiply(d.mass_scale),
            "actuator_gainprm": model.actuator_gainprm.at[act, 0].multiply(d.thrust_scale),
            "actuator_dynprm": model.actuator_dynprm.at[act, 0].multiply(d.motor_tau_scale),
        })
        return state.replace(xfrc_applied=state.xfrc_applied.at[b, :3].set(d.force_n)), model

    # Public API.

    def init(self, position: jax.Array, yaw_rad: jax.Array, velocity: jax.Array | None = None):
        """A vehicle hovering at rest at position (3,) m with heading yaw_rad, rotors already at
        hover thrust, and the matching controller state: (physics state, ControllerState).
        `velocity` (3,) m/s world starts it moving instead (level, rotors at hover thrust; the
        controller's D term starts from that velocity).

        For "mjx" the Data's derived fields (xpos, ...) are those of the model's initial pose
        until the first step; read the vehicle through `kinematics`.
        """
        position = jnp.asarray(position, jnp.float32)
        quat = rotations.quat_from_yaw(yaw_rad)
        moving = velocity is not None
        velocity = jnp.asarray(velocity if moving else jnp.zeros(3), jnp.float32)
        state = self._make_state(position, quat, jnp.asarray(self.hover_thrust_n), velocity)
        ctrl = control.ControllerState.create(self.gains, yaw_rad)
        return state, (ctrl.replace(prev_velocity=velocity) if moving else ctrl)

    def select(self, where: jax.Array, new, old):
        """The physics state `new` where `where` (a () bool), else `old`, leaf by leaf.

        MuJoCo Warp keeps some of its Data shared by every world (the contact buffer and its
        counters, `_warp_shared_leaves`); those come from `old` unselected, as a select under
        vmap would batch them and MJX's Warp FFI then fails (an UnexpectedTracerError under
        jit + vmap). The vehicle has no contacts, so they hold nothing."""
        select = lambda a, b: jnp.where(where, a, b)
        if self._warp_shared is None:
            return jax.tree_util.tree_map(select, new, old)
        return jax.tree_util.tree_map_with_path(
            lambda path, a, b: b if jax.tree_util.keystr(path) in self._warp_shared else select(a, b),
            new, old)

    def kinematics(self, state) -> Kinematics:
        """The vehicle's Kinematics from either backend's state."""
        return self._read(state)

    def physics_step(self, state, rotor_cmd: jax.Array, model: mjx.Model | None = None,
                     disturbance: Disturbance | None = None):
        """One physics step with rotor thrust commands (4,) N; `model` overrides mjx_model;
        `disturbance` perturbs the vehicle (None: the model as it is)."""
        if disturbance is not None and self.backend == "mjx":
            state, model = self._disturb_mjx(state, model, disturbance)
        return self._step(state, rotor_cmd, model, disturbance)

    def control_period(self, state, ctrl_state: control.ControllerState, velocity_cmd: jax.Array,
                       model: mjx.Model | None = None, disturbance: Disturbance | None = None):
        """Advance one control period (env_config.substeps physics steps of 1 ms) under a
        horizontal velocity command (2,) m/s world. Returns (physics state, ControllerState).

        The multi-rate schedule is nested scans: each velocity period opens with the velocity
        stage and holds p_v / p_a attitude periods, each opening with the attitude stage and
        holding p_a / p_r rate periods, each opening with the rate stage (rate loop and mixer)
        and holding p_r physics steps (p = a loop's period in physics steps: 20, 4 and 1 by
        default). So every loop runs exactly at the substeps where substep % p == 0, reading
        the kinematics of that substep, as in a single 1 ms scan that selects the due loops on
        the substep index (tests/test_quadrotor.py checks the two agree), but no substep
        computes, then discards, a slower loop's update: on the CPU the rigid backend runs 4
        times faster this way, mjx 16 % faster.

        `model` is a per-environment mjx.Model (obstacle geometry written into it); the vehicle
        ignores obstacles since contacts are off, and the rigid backend ignores `model`.

        Each scan unrolls `self.unroll` physics steps' worth of its blocks per iteration
        (`EnvConfig.substep_unroll`: with the default 4, an attitude period's 4 rate periods;
        with 20, the whole period), which changes how XLA fuses, not what is computed.
        `disturbance` (held over the period) perturbs the vehicle and the velocity the
        velocity loop reads; None runs the model as it is.
        """
        g = self.gains
        velocity_cmd = jnp.asarray(velocity_cmd, jnp.float32)
        if disturbance is not None and self.backend == "mjx":
            state, model = self._disturb_mjx(state, model, disturbance)

        def physics(carry):
            phys, ctrl = carry
            return self._step(phys, ctrl.rotor_cmd, model, disturbance), ctrl

        u = self.unroll  # physics steps per scan iteration; a block of n steps unrolls u // n

        def rate_period(carry):
            phys, ctrl = carry
            ctrl = control.rate_stage(g, ctrl, self.kinematics(phys).body_rates)
            return _repeat(physics, g.rate_period, (phys, ctrl), u)

        def attitude_period(carry):
            phys, ctrl = carry
            ctrl = control.attitude_stage(g, ctrl, self.kinematics(phys).quat)
            # Unrolling lets XLA fuse across physics steps (docs/sources.md: an unroll of 4 is
            # the fastest MJX substep loop on an H200).
            return _repeat(rate_period, g.attitude_period // g.rate_period, (phys, ctrl),
                           u // g.rate_period)

        def velocity_period(carry):
            phys, ctrl = carry
            kin = self.kinematics(phys)
            velocity = kin.velocity if disturbance is None else kin.velocity + disturbance.velocity_error_mps
            ctrl = control.velocity_stage(g, ctrl, kin.position, velocity, velocity_cmd)
            return _repeat(attitude_period, g.velocity_period // g.attitude_period, (phys, ctrl),
                           u // g.attitude_period)

        return _repeat(velocity_period, self.substeps // g.velocity_period, (state, ctrl_state),
                       u // g.velocity_period)
