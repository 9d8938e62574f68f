"""The vehicle: its assets, its MJCF model and the physical parameters read from it.

The bottom of the import graph with `mjxnav.sim.layout` and `mjxnav.sim.rotations`: it imports nothing
of mjxnav but the config. `assets/quadrotor.xml` is the single source of truth for the vehicle;
`VehicleParams.from_model` reads mass, inertia, rotor geometry, thrust limits and motor lag from
a compiled `mujoco.MjModel` by name (the model may also hold an arena), and
`VehicleParams.allocation` is the one rotor allocation matrix the controller, the hover thrust
and the NumPy controller use. The physics backends that step it are in `mjxnav.sim.quadrotor`.
"""

from __future__ import annotations

import importlib.resources
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

ASSETS_DIR = Path(__file__).resolve().parents[2] / "assets"
"""The repository's assets folder (override with the MJXNAV_ASSETS environment variable)."""


def _packaged_assets() -> Path | None:
    """mjxnav/assets inside an installed package (pyproject.toml ships assets/ there)."""

    try:
        root = importlib.resources.files("mjxnav") / "assets"
    except (ImportError, TypeError):
        return None
    return Path(str(root)) if root.is_dir() else None


def asset_path(name: str) -> Path:
    """Path of a file in the assets folder: $MJXNAV_ASSETS if set, else the package data of an
    installed mjxnav (mjxnav/assets, found through importlib.resources), else `assets/` at the
    root of a source checkout."""
    if "MJXNAV_ASSETS" in os.environ:
        root = Path(os.environ["MJXNAV_ASSETS"])
    else:
        root = _packaged_assets() or ASSETS_DIR
    path = root / name
    if not path.is_file():
        raise FileNotFoundError(f"asset {name!r} not found in {root} (set MJXNAV_ASSETS)")
    return path


VEHICLE_BODY = "quadrotor"
"""Name of the vehicle's free body in the MJCF."""

MJX_DISABLED = (
    mujoco.mjtDisableBit.mjDSBL_CONSTRAINT,
    mujoco.mjtDisableBit.mjDSBL_EQUALITY,
    mujoco.mjtDisableBit.mjDSBL_FRICTIONLOSS,
    mujoco.mjtDisableBit.mjDSBL_LIMIT,
    mujoco.mjtDisableBit.mjDSBL_EULERDAMP,
    mujoco.mjtDisableBit.mjDSBL_WARMSTART,
    mujoco.mjtDisableBit.mjDSBL_SENSOR,
)
"""Stages a free body without contacts, joints limits, damping or sensors does not use. Turning
them off leaves the result unchanged (EULERDAMP with zero damping refactors the same mass
matrix) and lets MJX skip building an empty constraint problem and a second factorization."""


MJX_TRIMMED = (mujoco.mjtDisableBit.mjDSBL_SPRING, mujoco.mjtDisableBit.mjDSBL_DAMPER)
"""What `EnvConfig.mjx_trim` turns off beyond MJX_DISABLED: passive forces (the vehicle has no
springs or dampers, so MJX's spring-damper pass adds zeros)."""


def quadrotor_xml_path() -> Path:
    """Path of the vehicle MJCF, assets/quadrotor.xml (honours MJXNAV_ASSETS)."""
    return asset_path("quadrotor.xml")


def load_model(path: str | Path | None = None) -> mujoco.MjModel:
    """Compile an MJCF file (default: the bare vehicle, `quadrotor_xml_path()`)."""
    return mujoco.MjModel.from_xml_path(str(path or quadrotor_xml_path()))


def prepare_model(mj_model: mujoco.MjModel) -> mujoco.MjModel:
    """A copy of mj_model with the unused stages of MJX_DISABLED turned off."""
    model = mj_model.__copy__()
    for flag in MJX_DISABLED:
        model.opt.disableflags |= int(flag)
    return model


def trimmed_model(mj_model: mujoco.MjModel) -> mujoco.MjModel:
    """The vehicle alone, for stepping MJX (`EnvConfig.mjx_trim`): assets/quadrotor.xml without
    its geoms (visual only: no contacts, no mass) and cameras, with MJX_DISABLED and MJX_TRIMMED
    off, so a substep computes no geometry, camera or passive force that nothing reads. Raises
    ValueError when mj_model's vehicle, timestep, integrator or gravity differ from the file's
    (a model built from another vehicle cannot be trimmed this way)."""
    spec = mujoco.MjSpec.from_file(str(quadrotor_xml_path()))
    for element in [*spec.geoms, *spec.cameras, *spec.lights]:
        spec.delete(element)
    model = prepare_model(spec.compile())
    for flag in MJX_TRIMMED:
        model.opt.disableflags |= int(flag)
    ours, theirs = VehicleParams.from_model(model), VehicleParams.from_model(mj_model)
    same = (ours.timestep_s == theirs.timestep_s and model.opt.integrator == mj_model.opt.integrator
            and all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in
                    zip(jax.tree_util.tree_leaves(ours), jax.tree_util.tree_leaves(theirs))))
    if not same:
        raise ValueError("env.mjx_trim steps the vehicle of assets/quadrotor.xml; this model's "
                         "vehicle, timestep, integrator or gravity differ from it")
    return model


def _vehicle_ids(mj_model: mujoco.MjModel, body_name: str) -> tuple[int, int, np.ndarray]:
    """Body id, free joint id and the ids (4,) of the actuators on the body's sites."""
    body = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, body_name)
    if body < 0:
        raise ValueError(f"the model has no body named {body_name!r}")
    joint = int(mj_model.body_jntadr[body])
    if mj_model.body_jntnum[body] != 1 or mj_model.jnt_type[joint] != mujoco.mjtJoint.mjJNT_FREE:
        raise ValueError(f"body {body_name!r} must have exactly one free joint")
    on_site = mj_model.actuator_trntype == mujoco.mjtTrn.mjTRN_SITE
    site_body = mj_model.site_bodyid[np.clip(mj_model.actuator_trnid[:, 0], 0, None)]
    actuators = np.flatnonzero(on_site & (site_body == body))
    if actuators.size != 4:
        raise ValueError(f"body {body_name!r} must carry 4 site actuators (found {actuators.size})")
    return body, joint, actuators


@struct.dataclass
class VehicleParams:
    """Physical parameters of the vehicle, in the body frame (x forward, y left, z up)."""

    mass_kg: jax.Array  # ()
    inertia_kgm2: jax.Array  # (3,) principal moments about the body axes
    rotor_pos_m: jax.Array  # (4, 3) rotor hub positions relative to the centre of mass
    yaw_coef_m: jax.Array  # (4,) yaw moment per newton of thrust, signed by spin direction
    f_max_n: jax.Array  # (4,) most thrust per rotor
    motor_tau_s: jax.Array  # (4,) first-order motor time constants
    gravity_mps2: jax.Array  # (3,) world gravity vector
    timestep_s: float = struct.field(pytree_node=False)  # physics step

    @classmethod
    def from_model(cls, mj_model: mujoco.MjModel, body_name: str = VEHICLE_BODY) -> VehicleParams:
        """Read the parameters of the body `body_name` and its 4 site actuators (in actuator
        order) from a compiled model, checking the assumptions the controller and the rigid
        backend make: centre of mass at the body origin on principal axes, thrust along each
        site's z axis with unit gain, a `filterexact` lag and matching ctrl and act ranges
        starting at 0. Raises ValueError naming the first assumption that fails."""
        m = mj_model
        body, _, act = _vehicle_ids(m, body_name)
        if not np.allclose(m.body_ipos[body], 0.0, atol=1e-9):
            raise ValueError(f"body {body_name!r}: the inertial pos must be 0 0 0")
        if not np.allclose(m.body_iquat[body], [1, 0, 0, 0], atol=1e-9):
            raise ValueError(f"body {body_name!r}: the inertia must be diagonal in the body frame")
        sites = m.actuator_trnid[act, 0]
        if not np.allclose(m.site_quat[sites], [1, 0, 0, 0], atol=1e-9):
            raise ValueError("rotor sites must not be rotated (thrust along body z)")
        gear = m.actuator_gear[act]
        if not np.allclose(gear[:, :3], [0, 0, 1]) or not np.allclose(gear[:, 3:5], 0):
            raise ValueError("rotor gear must be 0 0 1 0 0 c (thrust and yaw moment on site z)")
        if (np.any(m.actuator_dyntype[act] != mujoco.mjtDyn.mjDYN_FILTEREXACT)
                or np.any(m.actuator_gaintype[act] != mujoco.mjtGain.mjGAIN_FIXED)
                or not np.allclose(m.actuator_gainprm[act, 0], 1.0)
                or np.any(m.actuator_biastype[act] != mujoco.mjtBias.mjBIAS_NONE)
                or np.any(m.actuator_actearly[act])):
            raise ValueError("rotors must be filterexact actuators with gain 1, no bias and "
                             "actearly off")
        ctrl, act_range = m.actuator_ctrlrange[act], m.actuator_actrange[act]
        if (not np.all(m.actuator_ctrllimited[act]) or not np.all(m.actuator_actlimited[act])
                or not np.allclose(ctrl, act_range) or not np.allclose(ctrl[:, 0], 0.0)):
            raise ValueError("rotor ctrlrange and actrange must both be [0, f_max]")
        if not np.allclose(m.opt.gravity[:2], 0.0) or m.opt.gravity[2] >= 0:
            raise ValueError("gravity must point down the world z axis")
        f32 = lambda x: jnp.asarray(np.asarray(x), jnp.float32)
        return cls(
            mass_kg=f32(m.body_mass[body]),
            inertia_kgm2=f32(m.body_inertia[body]),
            rotor_pos_m=f32(m.site_pos[sites]),
            yaw_coef_m=f32(gear[:, 5]),
            f_max_n=f32(ctrl[:, 1]),
            motor_tau_s=f32(m.actuator_dynprm[act, 0]),
            gravity_mps2=f32(m.opt.gravity),
            timestep_s=float(m.opt.timestep),
        )

    def allocation(self) -> jax.Array:
        """(4, 4) matrix A with (thrust N, torque N m about body x, y, z) = A @ rotor thrusts (4,):
        a rotor at r pushing T along body z gives the roll moment y T and the pitch moment -x T
        (r x (0, 0, T)), and the drag moment yaw_coef T, signed by its spin direction."""
        return jnp.stack([
            jnp.ones(4, jnp.float32),
            jnp.asarray(self.rotor_pos_m[:, 1], jnp.float32),
            -jnp.asarray(self.rotor_pos_m[:, 0], jnp.float32),
            jnp.asarray(self.yaw_coef_m, jnp.float32),
        ])

    def hover_thrust_n(self) -> jax.Array:
        """Thrust per rotor (4,) N that holds the vehicle still: m g shared with zero torque."""
        weight = self.mass_kg * jnp.linalg.norm(self.gravity_mps2)
        return jnp.linalg.pinv(self.allocation()) @ jnp.stack([weight, 0.0, 0.0, 0.0])


