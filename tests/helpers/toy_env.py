"""A point mass that flies to a goal: a seconds-fast stand-in for NavEnv that keeps its contract.

The mass follows a velocity command with a first-order lag inside a square box. Episodes end by
reaching the goal (success, a termination), by leaving the box (a collision, a termination) or
by reaching `max_steps` (a truncation). The env resets itself with a fresh random start and
goal, exactly as NavEnv promises:

- on a step that ends an episode, `done == 1`, `obs` is the next episode's first observation and
  `info["final_obs"]` the observation before the reset (elsewhere final_obs equals obs);
- `info["truncation"] == 1` only when the episode ended at the step limit;
- `metrics` has the same keys after reset and step: `reward/<term>` per step, `episode/done`,
  and `episode/return`, `episode/success`, `episode/collision`, `episode/length` valid where
  `episode/done == 1`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State
from flax import struct


@struct.dataclass
class PointMass:
    """The toy's physical state (its `pipeline_state`)."""

    pos: jax.Array
    """(2,) position, m."""
    vel: jax.Array
    """(2,) velocity, m/s."""
    goal: jax.Array
    """(2,) goal position, m."""
    prev_action: jax.Array
    """(2,) last action received, in [-1, 1]."""


class ToyEnv(Env):
    """2-D go-to-goal with obs [dx/box, dy/box, vx/v_max, vy/v_max, previous action (2)]."""

    def __init__(self, max_steps: int = 40, box_m: float = 2.0, dt_s: float = 0.1,
                 max_speed_mps: float = 1.0, velocity_lag: float = 0.5,
                 goal_radius_m: float = 0.25, k_progress: float = 1.0, k_goal: float = 1.0,
                 k_collision: float = -1.0):
        self.max_steps = max_steps
        self.box_m = box_m
        self.dt_s = dt_s
        self.max_speed_mps = max_speed_mps
        self.velocity_lag = velocity_lag
        self.goal_radius_m = goal_radius_m
        self.k_progress = k_progress
        self.k_goal = k_goal
        self.k_collision = k_collision

    @property
    def observation_size(self) -> int:
        return 6

    @property
    def action_size(self) -> int:
        return 2

    @property
    def backend(self) -> str:
        return "toy"

    def _sample(self, key: jax.Array) -> PointMass:
        start_key, goal_key = jax.random.split(key)
        half = 0.75 * self.box_m
        zeros = jnp.zeros((2,), jnp.float32)
        return PointMass(
            pos=jax.random.uniform(start_key, (2,), jnp.float32, -half, half),
            vel=zeros,
            goal=jax.random.uniform(goal_key, (2,), jnp.float32, -half, half),
            prev_action=zeros,
        )

    def _obs(self, pm: PointMass) -> jax.Array:
        return jnp.concatenate([(pm.goal - pm.pos) / self.box_m,
                                pm.vel / self.max_speed_mps, pm.prev_action])

    def reset(self, rng: jax.Array) -> State:
        rng, key = jax.random.split(rng)
        pm = self._sample(key)
        obs = self._obs(pm)
        zero = jnp.zeros((), jnp.float32)
        metrics = {
            "reward/progress": zero, "reward/goal": zero, "reward/collision": zero,
            "episode/done": zero, "episode/return": zero, "episode/success": zero,
            "episode/collision": zero, "episode/length": zero,
        }
        info = {
            "rng": rng,
            "final_obs": obs,
            "truncation": zero,
            "steps": jnp.zeros((), jnp.int32),
            "episode_return": zero,
        }
        return State(pipeline_state=pm, obs=obs, reward=zero, done=zero, metrics=metrics,
                     info=info)

    def step(self, state: State, action: jax.Array) -> State:
        action = jnp.clip(action, -1.0, 1.0)
        pm = state.pipeline_state
        vel = pm.vel + self.velocity_lag * (self.max_speed_mps * action - pm.vel)
        pos = pm.pos + vel * self.dt_s
        moved = PointMass(pos=pos, vel=vel, goal=pm.goal, prev_action=action)

        dist_before = jnp.linalg.norm(pm.goal - pm.pos)
        dist = jnp.linalg.norm(pm.goal - pos)
        success = dist < self.goal_radius_m
        collision = jnp.any(jnp.abs(pos) > self.box_m)
        steps = state.info["steps"] + 1
        terminated = success | collision
        truncated = (steps >= self.max_steps) & ~terminated
        done = terminated | truncated

        terms = {
            "reward/progress": self.k_progress * (dist_before - dist),
            "reward/goal": jnp.where(success, self.k_goal, 0.0),
            "reward/collision": jnp.where(collision & ~success, self.k_collision, 0.0),
        }
        reward = sum(terms.values())
        episode_return = state.info["episode_return"] + reward
        final_obs = self._obs(moved)

        rng, key = jax.random.split(state.info["rng"])
        fresh = self._sample(key)
        next_pm = jax.tree.map(lambda f, m: jnp.where(done, f, m), fresh, moved)
        f32 = lambda b: b.astype(jnp.float32)
        metrics = {
            **terms,
            "episode/done": f32(done),
            "episode/return": episode_return,
            "episode/success": f32(success),
            "episode/collision": f32(collision & ~success),
            "episode/length": f32(steps),
        }
        info = {
            "rng": rng,
            "final_obs": final_obs,
            "truncation": f32(truncated),
            "steps": jnp.where(done, 0, steps),
            "episode_return": jnp.where(done, 0.0, episode_return),
        }
        return State(pipeline_state=next_pm, obs=self._obs(next_pm), reward=reward,
                     done=f32(done), metrics=metrics, info=info)
