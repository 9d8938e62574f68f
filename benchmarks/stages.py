"""The stages section: each stage of `NavEnv.step` alone, at one num_envs, with the env harness.

One builder per stage, `build(inputs: StageInputs) -> (body, carry, xs)` for
`harness.measure`; `stage_table` lists them with their backend and a description, in the order
they are measured. Where a stage is a piece of the step, the builder times the library's own
function for it, the one `NavEnv.step` calls (`mjxnav.task.env.step_outcome`,
`mjxnav.task.env.lidar_ranges`, `NavEnv.physics_model`, `Quadrotor.control_period`), so that the
benchmark holds no copy of the environment's logic. Two stages need the vehicle held still
instead, and get it from the stubs below (`_FrozenQuadrotor`, `_HoveringQuadrotor`).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.harness import (Clock, Settings, env_config, fmt_rate, guarded, log, make_env,
                                measure, random_actions, reset_batch, skipped, strong)
from benchmarks.report import Report, env_point
from mjxnav.sim import arena
from mjxnav.task import env as navenv
from mjxnav.config import EnvConfig, to_dict
from mjxnav.task.env import NavEnv
from mjxnav.sim.quadrotor import Quadrotor
from mjxnav.sim.rotations import quat_from_yaw

# ------------------------------------------------------------------------- vehicle stubs


class _FrozenQuadrotor(Quadrotor):
    """The physics step is the identity: control_period then runs only the controller's loops,
    on the production schedule (velocity 50 Hz, attitude 250 Hz, rate and mixer 1 kHz).

    control_period steps the backend through the `_step` that Quadrotor.__init__ picks (not
    through the public physics_step), so that is what is replaced; the `controller` builder
    checks that the vehicle indeed stays where it is."""

    def __init__(self, mj_model, env_config: EnvConfig):
        super().__init__(mj_model, env_config)
        self._step = lambda state, rotor_cmd, model, disturbance: state


class _HoveringQuadrotor(Quadrotor):
    """control_period leaves vehicle and controller as they are (whatever else it is given:
    model, disturbance)."""

    def control_period(self, state, ctrl_state, velocity_cmd, *args, **kwargs):
        return state, ctrl_state


class _StaticVehicleEnv(NavEnv):
    """NavEnv whose vehicle does not move: its step is everything but physics and controller
    (LiDAR, observation, reward, collision, episode bookkeeping, the auto-reset draw)."""

    def __init__(self, config: EnvConfig):
        super().__init__(config)
        self.vehicle = _HoveringQuadrotor(self.vehicle.mj_model, config)


# ------------------------------------------------------------------------------- inputs


class StageInputs:
    """What the builders share: one env per backend, num_envs, the random keys, and a random
    reset batch per backend, built on first use (so that only measured stages allocate)."""

    def __init__(self, settings: Settings, key: jax.Array):
        self.num_envs = settings.stage_num_envs
        self.scan_steps = settings.scan_steps
        self.envs = {b: make_env(env_config(b)) for b in settings.backends}
        self.first_backend = next(iter(self.envs))
        self.config = self.envs[self.first_backend].config
        (self.k_reset, self.k_cmd, self.k_yaw, self.k_act, self.k_vel,
         self.k_keys) = jax.random.split(key, 6)
        self._states: dict[str, Any] = {}

    def state(self, backend: str | None = None):
        """The batched reset State of `backend`'s env (default: the first backend's)."""
        backend = backend or self.first_backend
        if backend not in self._states:
            self._states[backend] = reset_batch(self.envs[backend], self.num_envs,
                                                self.k_reset)[0]
        return self._states[backend]

    def actions(self) -> jax.Array:
        """(scan_steps, num_envs, 2) policy actions uniform in [-1, 1]."""
        return random_actions(self.k_act, self.scan_steps, self.num_envs)

    def commands(self) -> jax.Array:
        """The same actions as velocity commands, m/s."""
        return self.actions() * self.config.max_speed_cmd_mps

    def yaws(self) -> jax.Array:
        """(num_envs,) headings uniform in [-pi, pi)."""
        return jax.random.uniform(self.k_yaw, (self.num_envs,), minval=-np.pi, maxval=np.pi)


Build = Callable[[StageInputs], tuple]
"""A stage's builder: inputs -> (body(carry, x) -> carry, carry, xs or None)."""


# ------------------------------------------------------------------------------ builders


def env_step(backend: str) -> Build:
    """The full NavEnv.step of `backend`, under random actions."""
    def build(inp: StageInputs):
        step = jax.vmap(inp.envs[backend].step)
        return (lambda s, a: strong(step(s, a))), inp.state(backend), inp.actions()
    return build


def static_vehicle_step(inp: StageInputs):
    """NavEnv.step with the vehicle held still (rigid state), under random actions."""
    env = _StaticVehicleEnv(env_config("rigid"))
    step = jax.vmap(env.step)
    state = reset_batch(env, inp.num_envs, inp.k_reset)[0]
    return (lambda s, a: strong(step(s, a))), state, inp.actions()


def _substeps(vehicle: Quadrotor, step: Callable) -> Callable:
    """phys -> phys after vehicle.substeps applications of step (a lax.scan)."""
    def run(phys):
        return jax.lax.scan(lambda p, _: (step(p), None), phys, None, length=vehicle.substeps)[0]
    return run


def physics(backend: str, per_env_model: bool = False) -> Build:
    """vehicle.substeps physics steps under fixed per-env rotor commands (hover +- 2 %), on the
    shared model or (per_env_model) on each env's `NavEnv.physics_model`."""
    def build(inp: StageInputs):
        env = inp.envs[backend]
        vehicle = env.vehicle
        st = inp.state(backend)
        hover = vehicle.params.hover_thrust_n()
        cmd = hover * (1.0 + 0.02 * jax.random.normal(inp.k_cmd, (inp.num_envs, 4)))

        def one(phys, rotor_cmd, layout):
            model = env.physics_model(layout) if per_env_model else None
            return _substeps(vehicle, lambda p: vehicle.physics_step(p, rotor_cmd, model))(phys)

        def body(carry, _):
            phys, rotor_cmd, layout = carry
            return jax.vmap(one)(phys, rotor_cmd, layout), rotor_cmd, layout

        return body, (st.pipeline_state, cmd, st.info["nav"].layout), None
    return build


def control_period(backend: str) -> Build:
    """Quadrotor.control_period under random velocity commands, on each env's
    NavEnv.physics_model (mjx; None for rigid), as NavEnv.step calls it."""
    def build(inp: StageInputs):
        env = inp.envs[backend]
        st = inp.state(backend)

        def one(phys, ctrl, command, layout):
            return env.vehicle.control_period(phys, ctrl, command, env.physics_model(layout))

        def body(carry, command):
            phys, ctrl, layout = carry
            phys, ctrl = jax.vmap(one)(phys, ctrl, command, layout)
            return phys, ctrl, layout

        return body, (st.pipeline_state, st.info["nav"].ctrl, st.info["nav"].layout), inp.commands()
    return build


def controller(inp: StageInputs):
    """control_period of a _FrozenQuadrotor (rigid state): the controller's loops alone."""
    backend = "rigid" if "rigid" in inp.envs else inp.first_backend
    env = inp.envs[backend]
    frozen = _FrozenQuadrotor(env.vehicle.mj_model, dataclasses.replace(env.config,
                                                                         backend="rigid"))
    st = inp.state(backend)
    phys0 = jax.jit(jax.vmap(frozen.init))(
        jnp.concatenate([st.info["nav"].layout.start, jnp.ones((inp.num_envs, 1))], axis=-1),
        inp.yaws())[0]
    one = jax.tree.map(lambda x: x[0], (phys0, st.info["nav"].ctrl))
    moved = jax.jit(frozen.control_period)(*one, jnp.array([1.0, 0.0], jnp.float32))[0]
    if not all(jax.tree.leaves(jax.tree.map(lambda a, b: bool(jnp.all(a == b)), moved, one[0]))):
        raise RuntimeError("_FrozenQuadrotor moved: Quadrotor.control_period no longer steps "
                           "through _step; update the stub")

    def body(carry, command):
        phys, ctrl = carry
        return jax.vmap(frozen.control_period)(phys, ctrl, command)

    return body, (phys0, st.info["nav"].ctrl), inp.commands()


def lidar_scan(inp: StageInputs):
    """mjxnav.task.env.lidar_ranges (the scan NavEnv.step observes) at random headings; the pose
    drifts with each result."""
    cfg = inp.config
    st = inp.state()
    scan = jax.vmap(lambda lay, p, y, k: navenv.lidar_ranges(cfg, lay, p, quat_from_yaw(y), k))

    def body(carry, _):
        layout, p, y, k = carry
        ranges = scan(layout, p, y, k)
        return layout, p + 1e-6 * ranges[:, :3], y + 0.01, k

    return body, (st.info["nav"].layout, st.info["nav"].final_position, inp.yaws(), st.info["nav"].rng), None


def layout_sampling(inp: StageInputs):
    """The configured arena's sampler, a fresh layout per env and step."""
    cfg = inp.config
    sample = jax.vmap(arena.sampler(cfg.scenario, cfg.arena))
    keys = jax.random.split(inp.k_keys, inp.num_envs)

    def body(carry, _):
        keys_, _layout = carry
        keys_ = jax.vmap(lambda k: jax.random.split(k)[0])(keys_)
        return keys_, sample(keys_)

    return body, (keys, jax.jit(sample)(keys)), None


def env_reset(inp: StageInputs):
    """NavEnv.reset, fresh keys every step."""
    env = inp.envs[inp.first_backend]
    reset = jax.vmap(env.reset)

    def body(carry, _):
        keys_, _state = carry
        keys_ = jax.vmap(lambda k: jax.random.split(k)[0])(keys_)
        return keys_, strong(reset(keys_))

    return body, (jax.random.split(inp.k_keys, inp.num_envs),
                  reset_batch(env, inp.num_envs, inp.k_reset)[0]), None


OUTCOME_INFO = ("prev_dist", "prev_velocity", "inside", "reached", "step", "reward_weights")
"""The keys of info that mjxnav.task.env.step_outcome reads."""


def reward_and_collision(inp: StageInputs):
    """mjxnav.task.env.step_outcome (goal events, collision and time-limit tests, reward) at
    positions that move with random velocities, the episode's bookkeeping carried on."""
    cfg = inp.config
    st = inp.state()
    n = inp.num_envs
    velocity = jnp.concatenate([2.0 * jax.random.normal(inp.k_vel, (n, 2)), jnp.zeros((n, 1))],
                               axis=-1)
    outcome = jax.vmap(functools.partial(navenv.step_outcome, cfg))

    def body(carry, _):
        layout, position, velocity_, other_velocity, info = carry
        out = outcome(layout, position, velocity_, info)
        info = {**info, "prev_dist": out.shaping_dist, "prev_velocity": velocity_[:, :2],
                "inside": out.inside, "reached": out.reached, "step": out.step}
        position = position + cfg.control_period_s * velocity_ + 1e-9 * out.reward[:, None]
        return strong((layout, position, other_velocity, velocity_, info))

    info = {k: st.info[k] for k in OUTCOME_INFO}
    return body, (st.info["nav"].layout, st.info["nav"].final_position, velocity[::-1], velocity,
                  info), None


# -------------------------------------------------------------------------------- table


@dataclass(frozen=True)
class Stage:
    """One row of the stages section."""

    backend: str | None
    """The backend it measures (None: independent of the backend)."""
    what: str
    """What it times, for the table."""
    build: Build


def stage_table(backends: tuple[str, ...], config: EnvConfig) -> dict[str, Stage]:
    """name -> Stage of every stage measured with these backends, in measuring order (after
    the full steps, the most telling first). `config`: the benchmarked env's configuration."""
    a = config.arena
    table = {f"env_step_{b}": Stage(b, "the full NavEnv.step", env_step(b)) for b in backends}
    if "mjx" in backends:
        table["mjx_physics"] = Stage(
            "mjx", "20 x mjx.step with fixed per-env rotor commands (hover +- 2 %), shared model",
            physics("mjx"))
    if "rigid" in backends:
        table["rigid_physics"] = Stage(
            "rigid", "20 x quadrotor.rigid_step with fixed per-env rotor commands",
            physics("rigid"))
    for b in backends:
        table[f"control_period_{b}"] = Stage(
            b, "Quadrotor.control_period: 20 substeps of controller + physics"
            + (" (per-env model)" if b == "mjx" else ""), control_period(b))
    table["controller"] = Stage(
        None, ("Quadrotor.control_period with the physics step replaced by the identity: the "
               "velocity (x1), attitude (x5), rate + mixer (x20) loops on frozen kinematics"),
        controller)
    table["lidar_scan"] = Stage(
        None, (f"env.lidar_ranges (lidar.scan at the vehicle's heading), "
               f"{config.lidar.num_beams} beams vs {a.max_walls} walls + {a.max_cylinders} "
               f"cylinders, random layouts and headings"), lidar_scan)
    table["env_step_static_vehicle"] = Stage(
        None, ("NavEnv.step with control_period replaced by the identity (rigid state): LiDAR, "
               "observation, reward, collision, bookkeeping, auto-reset draw"),
        static_vehicle_step)
    table["layout_sampling"] = Stage(
        None, f"arena.sampler('{config.scenario}') draw of a fresh layout (the auto-reset's arena "
              "draw)", layout_sampling)
    table["env_reset"] = Stage(
        None, "NavEnv.reset: layout draw + vehicle/controller init + LiDAR scan + observation",
        env_reset)
    table["reward_and_collision"] = Stage(
        None, ("env.step_outcome: goal distance, footprint clearance "
               "(arena.distance_to_obstacles), collision tests (in_bounds, altitude, finite), "
               "time limit, rewards.reward_terms"), reward_and_collision)
    if "mjx" in backends:
        table["mjx_physics_per_env_model"] = Stage(
            "mjx", ("20 x mjx.step as mjx_physics, on each env's model (NavEnv.physics_model: "
                    "arena.write_geoms per env, as NavEnv.step does)"),
            physics("mjx", per_env_model=True))
    return table


def stage_bodies(settings: Settings, key: jax.Array) -> dict[str, tuple]:
    """name -> (backend or None, description, builder); builder() -> (body, carry, xs).

    Builders run lazily so that only measured stages allocate their inputs.
    """
    inputs = StageInputs(settings, key)
    return {name: (s.backend, s.what, functools.partial(s.build, inputs))
            for name, s in stage_table(settings.backends, inputs.config).items()}


# ------------------------------------------------------------------------------ section


def _measure_stage(build: Callable, num_envs: int, settings: Settings) -> dict:
    body, carry, xs = build()
    return measure(body, carry, xs, num_envs, settings)


def stages_section(settings: Settings, clock: Clock, report: Report, key: jax.Array) -> dict:
    """Each stage of the env step alone at settings.stage_num_envs, with the env harness."""
    n = settings.stage_num_envs
    out = {"what": "each stage alone, jax.vmap over num_envs, lax.scan of scan_steps calls",
           "num_envs": n, "config": {b: to_dict(env_config(b)) for b in settings.backends},
           "stages": {}}
    report.data["sections"]["stages"] = out
    for name, (backend, what, build) in stage_bodies(settings, key).items():
        reused = (env_point(report, backend, n, env_config(backend))
                  if name == f"env_step_{backend}" else None)
        if reused is not None:
            record = {**reused, "reused_from": "env section (same configuration and num_envs)"}
        elif clock.late():
            record = skipped("time budget")
        else:
            record = guarded(clock, f"stage {name}", _measure_stage, build, n, settings)
        out["stages"][name] = {"backend": backend, "what": what, **record}
        if record["status"] == "ok":
            log(clock, f"stage {name}: {fmt_rate(record['env_steps_per_s'])} env steps/s, "
                       f"{record['ms_per_step']:.3f} ms, compile {record['compile_s']:.1f} s")
        report.save(clock)
    full = {b: out["stages"].get(f"env_step_{b}", {}).get("ms_per_step") for b in ("mjx", "rigid")}
    for record in out["stages"].values():
        ms = record.get("ms_per_step")
        record["share_of_full_step"] = {
            b: (ms / f if ms is not None and f else None) for b, f in full.items()
            if record["backend"] in (None, b)}
    return out
