"""Held-out trials of a policy or a planner, batched and reproducible.

Each trial is the first episode of one environment: `scenario_layouts` draws `trials` layouts of
a scenario with keys derived from the evaluation seed and the scenario's name (so they are held
out from training, whose layouts come from the training seed); `run_trials` starts every
environment with `NavEnv.reset_to(layout)` and flies them all `episode_steps` steps in one
`lax.scan` (`mjxnav.learn.rollout.rollout`), with the policy mean (the default) or samples, and
returns the per-trial record (`mjxnav.evaluation.outcomes.Rollout`). `mjxnav.cli.evaluate`
(`python -m mjxnav.evaluate`) describes what an evaluation reports.
"""

from __future__ import annotations

import dataclasses
import functools
import zlib
from typing import Any, Protocol

import jax
import jax.numpy as jnp

from mjxnav import resources
from mjxnav.evaluation.outcomes import Rollout, classify
from mjxnav.learn import rollout as rollout_lib
from mjxnav.learn.networks import Policy
from mjxnav.sim import arena, motion
from mjxnav.sim.rotations import wrap_angle
from mjxnav.task.env import NavEnv


def layout_keys(scenario: str, trials: int, seed: int) -> jax.Array:
    """Keys of the evaluation layouts: a stream of `seed` and the scenario's name."""
    base = jax.random.fold_in(jax.random.PRNGKey(seed), zlib.crc32(scenario.encode()) & 0x7FFFFFFF)
    return jax.random.split(base, trials)


def trial_bytes(env) -> int:
    """Estimated bytes one trial of `run_trials` keeps: its environment state and, per step of
    `episode_steps`, the recorded position, velocity, yaw, alive flag and LiDAR ranges."""
    state = jax.eval_shape(env.reset, jax.ShapeDtypeStruct((2,), jnp.uint32))
    per_step = 4 * (env.config.lidar.num_beams + 8)
    return resources.tree_bytes(state) + env.config.episode_steps * per_step


def layouts_bytes(scenario: str, trials: int, arena_config) -> int:
    """Bytes of `scenario_layouts(scenario, trials, ...)` and their keys."""
    one = jax.eval_shape(lambda k: arena.scenario(scenario, k, arena_config), jax.random.PRNGKey(0))
    return trials * (resources.tree_bytes(one) + 8)


def check_trials_fit(env, trials: int, what: str) -> None:
    """A one-line `resources.TooLarge` (the estimate and the limit) when `trials` trials at once
    cannot fit the device's free memory; `what` names the option (e.g. "--trials 1000000")."""
    resources.check_fits(trials * trial_bytes(env), what)


def scenario_layouts(scenario: str, trials: int, seed: int, arena_config, jitter_m: float = 0.0):
    """`trials` layouts of a scenario, start positions optionally jittered by +-jitter_m."""
    keys = layout_keys(scenario, trials, seed)
    layouts = jax.vmap(lambda k: arena.scenario(scenario, k, arena_config))(keys)
    if jitter_m > 0:
        noise = jax.random.uniform(jax.random.PRNGKey(seed + 1), (trials, 2), minval=-jitter_m,
                                   maxval=jitter_m)
        layouts = layouts.replace(start=layouts.start + noise)
    return layouts


class Actor(Protocol):
    """What flies an evaluation: a batched, jittable map from observations to actions.

    `init(params, layouts, obs)` gives the actor's carry (any pytree, e.g. a planner's per-env
    mode or distance field) for N environments at their reset: layouts (N, ...) and obs
    (N, observation_size). `act(params, carry, obs, info, key)` maps the batched observation
    (N, observation_size), the env's batched `state.info` and one PRNG key to actions (N, 2) in
    [-1, 1] (the env scales them by `max_speed_cmd_mps`) and the next carry; it may return a
    third element, per-step extras (leaves (N, ...): what it read and decided), which the
    rollout stacks into `Rollout.extras` (leaves (T, N, ...); `mjxnav.runs.distill` records
    its labels so). Implementations must be hashable (frozen dataclasses): the compiled
    rollout is cached per (env, actor).
    """

    def init(self, params: Any, layouts: arena.Layout, obs: jax.Array) -> Any: ...

    def act(self, params: Any, carry: Any, obs: jax.Array, info: dict,
            key: jax.Array) -> tuple[jax.Array, Any]: ...


@dataclasses.dataclass(frozen=True)
class PolicyActor:
    """A trained policy as an `Actor`: `networks.act` on the batch, no carry; params are the
    policy's parameters (a jit argument, so one compiled rollout serves every checkpoint)."""

    networks: Any
    deterministic: bool = True

    def init(self, params, layouts, obs):
        return ()

    def act(self, params, carry, obs, info, key):
        return self.networks.act(params, obs, key, self.deterministic), carry


@functools.lru_cache(maxsize=8)
def _rollout_fn(env, actor):
    steps = env.config.episode_steps

    def run(params, layouts, key, perturbations):
        n = layouts.start.shape[0]
        k_reset, k_act = jax.random.split(key)
        reset_keys = jax.random.split(k_reset, n)
        state = (jax.vmap(env.reset_to)(layouts, reset_keys) if perturbations is None
                 else jax.vmap(env.reset_to)(layouts, reset_keys, perturbations))
        names = [k for k in state.metrics if k.startswith("episode/")]

        def policy(state, step_key, carry):
            out = actor.act(params, carry, state.obs, state.info, step_key)
            return out[0], out[1], (out[2] if len(out) > 2 else None)

        def record(step: rollout_lib.Step):
            info = step.next_state.info
            return (info["nav"].final_position, info["nav"].final_velocity, info["nav"].final_yaw, step.alive,
                    env.obs_layout.decode(step.state.obs[0], "lidar"), step.extras)

        def outcome(acc, step: rollout_lib.Step):
            """The first episode's episode/* figures and its top speed."""
            result, max_speed = acc
            metrics = step.next_state.metrics
            result = {k: jnp.where(step.first_end, metrics[k], result[k]) for k in names}
            speed = jnp.linalg.norm(step.next_state.info["nav"].final_velocity[:, :2], axis=-1)
            max_speed = jnp.where(step.alive, jnp.maximum(max_speed, speed), max_speed)
            return result, max_speed

        zeros = jnp.zeros((n,), jnp.float32)
        unroll = rollout_lib.rollout(jax.vmap(env.step), policy, state, k_act, steps,
                                     carry=actor.init(params, layouts, state.obs), record=record,
                                     fold=(({k: zeros for k in names}, zeros), outcome))
        pos, vel, yaw, alive, ranges, extras = unroll.records
        result, max_speed = unroll.fold
        outcome = {k.removeprefix("episode/"): v for k, v in result.items()}
        outcome["max_speed_mps"] = max_speed
        outcome["max_heading_drift_deg"] = heading_drift_deg(yaw, alive, state.info["nav"].final_yaw)
        outcome["ended"] = unroll.ended.astype(jnp.float32)
        return Rollout(layouts=layouts, position=pos, velocity=vel, alive=alive, ranges=ranges,
                       outcome=outcome, yaw=yaw, extras=extras)

    return jax.jit(run)


def rollout_program(env, actor):
    """The jitted program `run_trials` flies: `(params, layouts, key, perturbations) ->
    Rollout` (perturbations None: the env draws its own), one episode per layout, without
    the host-side failure classes; callable inside another jit (`mjxnav.runs.distill`
    collects its data with it). Cached per (env, actor)."""
    return _rollout_fn(env, actor)


@functools.lru_cache(maxsize=8)
def moving_env(env: NavEnv) -> NavEnv:
    """`env`'s config with the obstacle motion on (`NavEnv(config, moving=True)`), built once:
    trials of a moving scenario flown by a policy or a planner whose own scenario is static."""
    return NavEnv(env.config, moving=True)


def heading_drift_deg(yaw: jax.Array, alive: jax.Array, start_yaw: jax.Array) -> jax.Array:
    """(N,) the largest turn of the heading away from the episode's first, degrees, over each
    trial's steps: yaw (T, N) and alive (T, N) as in `Rollout`, start_yaw (N,) rad (the heading
    at reset, any start offset included). The controller holds the start heading; this is how
    far it drifted (the README's known limit)."""
    turn = jnp.abs(wrap_angle(yaw - start_yaw))
    return jnp.degrees(jnp.max(jnp.where(alive, turn, 0.0), axis=0))


def as_actor(policy, deterministic: bool = True) -> tuple[Any, Any]:
    """(actor, params) of a `Policy` (wrapped in `PolicyActor`) or of an `Actor` (params None)."""
    if isinstance(policy, Policy):
        return PolicyActor(policy.networks, bool(deterministic)), policy.params
    return policy, None


def run_trials(policy, env, layouts, seed: int = 0, deterministic: bool = True,
               params: Any = None, perturbations=None) -> Rollout:
    """Fly one episode per layout (leading axis N) with a `Policy` or an `Actor`; see the
    module docstring. `params` are passed to an Actor's `init`/`act` (a jit argument, e.g. a
    foreign trainer's weights, so that one compiled rollout serves every set).
    `perturbations` (a `randomize.Perturbation`, leaves (N, ...)) fixes each trial's
    perturbation (the env's randomization must be on; without them it draws its own).
    Rollout.outcome also gets `failure_class` and `collision_unseen` (see `classify`).
    Layouts with moving cylinders fly in `moving_env(env)` when `env` itself is static."""
    actor, own = as_actor(policy, deterministic)
    params = own if params is None else params
    moving = motion.moves(layouts)
    if moving and not env.motion.moving:
        env = moving_env(env)
    rollout = _rollout_fn(env, actor)(params, layouts, jax.random.PRNGKey(seed), perturbations)
    classes, unseen = classify(rollout, env.config, moving=moving)
    return rollout.replace(outcome={**rollout.outcome, "failure_class": classes,
                                    "collision_unseen": unseen.astype(jnp.float32)})


