"""A collision budget for PPO: a Lagrangian multiplier on the collision rate (constrained PPO).

`PPOConfig.collision_budget` >= 0 turns it on. The learner then maximizes the return subject to
E[collisions per episode] <= budget by the Lagrangian relaxation of a constrained MDP (Altman,
"Constrained Markov Decision Processes", 1999; as PPO-Lagrangian in Ray, Achiam and Amodei,
"Benchmarking Safe Exploration in Deep Reinforcement Learning", OpenAI 2019): every step that
ends in a collision is charged `multiplier` on top of the env's own reward (R_ng's k_obs), and
after each iteration the multiplier takes a projected gradient-ascent step on the constraint,

    multiplier <- clip(multiplier + lr * (collision_rate - budget), 0, multiplier_max),

with `collision_rate` the fraction of the episodes that ended in the iteration's rollout by a
collision (over every data-parallel member). So the charge grows while the policy collides more
often than the budget allows and decays back to 0 once it does not. Not in the paper, whose
reward (Eq. 7) charges a fixed k_obs.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from mjxnav.config import PPOConfig

COLLISION_METRIC = "episode/collision"
"""The env metric (per step, 1.0 on a step whose episode ended by a collision) that is charged."""


@struct.dataclass
class CollisionConstraint:
    """The multiplier's state, carried in `TrainState.constraint` (None when off)."""

    multiplier: jax.Array  # () float32 >= 0, reward charged per collision
    budget: jax.Array  # () float32 in [0, 1], collisions per episode allowed (a sweep varies it)


def enabled(ppo: PPOConfig) -> bool:
    return ppo.collision_budget >= 0


def init(ppo: PPOConfig) -> CollisionConstraint | None:
    """The state at the start of a run: the multiplier at `collision_multiplier_init`, or None."""
    if not enabled(ppo):
        return None
    return CollisionConstraint(multiplier=jnp.asarray(ppo.collision_multiplier_init, jnp.float32),
                               budget=jnp.asarray(ppo.collision_budget, jnp.float32))


def penalize(rewards: jax.Array, collisions: jax.Array,
             constraint: CollisionConstraint | None) -> jax.Array:
    """`rewards` less `multiplier` where `collisions` is 1 (any shape, broadcast); unchanged
    when off."""
    if constraint is None:
        return rewards
    return rewards - constraint.multiplier * collisions


def update(constraint: CollisionConstraint | None, collision_rate: jax.Array,
           ppo: PPOConfig) -> CollisionConstraint | None:
    """One projected ascent step of the multiplier on (collision_rate - budget). A budget of 1
    never binds: from 0 the multiplier stays 0, the run of no budget at all."""
    if constraint is None:
        return None
    step = ppo.collision_multiplier_lr * (collision_rate - constraint.budget)
    return constraint.replace(multiplier=jnp.clip(constraint.multiplier + step, 0.0,
                                                  ppo.collision_multiplier_max))
