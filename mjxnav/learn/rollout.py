"""One rollout primitive: a policy flying an environment for a fixed number of steps in one
`lax.scan` (in the spirit of brax's `brax/training/acting.py::generate_unroll`).

    result = rollout.rollout(jax.vmap(env.step), policy, state, key, steps,
                             record=lambda step: {"position": step.next_state.info["nav"].final_position})
    result.state             # the environments after `steps` steps
    result.records           # {"position": (T, B, 3)}: what `record` returned, stacked over steps

`policy(state, key, carry) -> (action, carry, extras)` is called once per step with the state
before the step, that step's key (one of `jax.random.split(key, steps)`, or None when `key` is
None) and the policy's carry (any pytree: a planner's mode, say; `()` for none); `extras` is
anything else of the step the recorder should see (the sampled action before clipping, its
log-probability). `step_fn(state, action) -> state` steps the environments: `jax.vmap(env.step)`
for a batch (leading axis B), `env.step` for one environment; anything jittable (a trainer
wraps it to fix dtypes).

Each step is described to the recorders by a `Step`: the state before and after, the action,
the extras, and `alive` / `first_end`, which follow each environment's *first* episode (the
evaluation trial: `alive` is true on every step of it, the one it ends on included,
`first_end` on the step it ends). `record(step)` returns the per-step pytree stacked into
`records` ([T, ...]); `fold=(init, fn)` carries an accumulator through the steps,
`fn(acc, step) -> acc` (the outcome of each first episode, say, without keeping every step).

Everything is traced: call it inside `jax.jit` (the callers cache their jitted functions per
env and policy, so a second call does not compile again).
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Step:
    """What a recorder sees of one step (leaves batched as the environment state is)."""

    state: Any
    """The environment state before the step (its `obs` is what the policy read)."""
    action: jax.Array
    """The action the environments were stepped with."""
    extras: Any
    """The policy's per-step extras (None if it returned none)."""
    next_state: Any
    """The environment state after the step (after any auto-reset)."""
    key: Any
    """The step's PRNG key (None without one)."""
    alive: jax.Array
    """bool: the step belongs to the environment's first episode."""
    first_end: jax.Array
    """bool: the first episode ended on this step."""


@struct.dataclass
class Unroll:
    """What `rollout` returns."""

    state: Any
    """The environments after the last step."""
    carry: Any
    """The policy's final carry."""
    records: Any
    """`record`'s outputs stacked over the steps, every leaf [T, ...] (None without `record`)."""
    fold: Any
    """The final accumulator of `fold` (None without one)."""
    ended: jax.Array
    """bool: whether each environment's first episode ended within the steps."""


Policy = Callable[[Any, Any, Any], tuple[jax.Array, Any, Any]]
"""policy(state, key, carry) -> (action, carry, extras)."""


def stateless(act: Callable[[Any, Any], jax.Array]) -> Policy:
    """A `Policy` from `act(state, key) -> action`, with no carry and no extras."""

    def policy(state, key, carry):
        return act(state, key), carry, None

    return policy


def rollout(step_fn: Callable, policy: Policy, state, key, steps: int, *, carry=(),
            record: Callable[[Step], Any] | None = None,
            fold: tuple[Any, Callable[[Any, Step], Any]] | None = None) -> Unroll:
    """Fly `policy` for `steps` steps from `state` (see the module docstring)."""
    fold_init, fold_fn = fold if fold is not None else (None, None)

    def body(c, step_key):
        state, policy_carry, ended, acc = c
        action, policy_carry, extras = policy(state, step_key, policy_carry)
        next_state = step_fn(state, action)
        alive = ~ended
        first_end = (next_state.done > 0) & alive
        step = Step(state=state, action=action, extras=extras, next_state=next_state,
                    key=step_key, alive=alive, first_end=first_end)
        out = record(step) if record is not None else None
        acc = fold_fn(acc, step) if fold_fn is not None else acc
        return (next_state, policy_carry, ended | first_end, acc), out

    ended = jnp.zeros(jnp.shape(state.done), bool)
    keys = None if key is None else jax.random.split(key, steps)
    (state, carry, ended, acc), records = jax.lax.scan(
        body, (state, carry, ended, fold_init), keys, length=steps)
    return Unroll(state=state, carry=carry, records=records, fold=acc, ended=ended)
