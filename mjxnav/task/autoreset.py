"""When `NavEnv` draws the layout an auto-reset starts (`EnvConfig.layout_draw`; not in the paper).

An environment that ends an episode starts the next one on the same step, branch-free under
`vmap`: the new episode is computed for every environment and selected where `done`. What
differs is where its layout comes from. `stage(config)` chooses at build time:

- `EveryStep` ("step", the default): every step draws a fresh layout for every environment
  (`mjxnav.sim.arena.sampler`; with `EnvConfig.curriculum` on, from the key the curriculum
  picks) and keeps it where the episode ended. Episodes last hundreds of steps, so almost every
  draw is thrown away, and a mix of generators (`lax.switch` under `vmap`) computes every
  generator. No state (`()`): the program of the environment before this option.
- `PerRollout` ("rollout"): each environment keeps a `Spare`, the next episode's layout and the
  key it came from, in `NavInfo.spare`; `NavEnv.refresh(state, key)` draws it (the learner calls
  it once per rollout, at the start of every `unroll_length` steps), and `step` starts an ended
  episode in the spare and draws nothing. An environment that ends two episodes between
  refreshes starts both in the same spare layout (its own start and goal included; the episode's
  randomization, start heading and velocity still come from the step's key); the curriculum
  flies such a second episode unkeyed (`mjxnav.task.curriculum.adopt`), and the step's
  `layout/spare_reused` metric marks it. With the curriculum on, the ended episode is recorded
  on the step it ends, as in "step"; the next level (fresh or replayed) is chosen at refresh.

`reset` and `reset_to` draw a spare too, from their own key, so a state is always ready to
step; a caller that never calls `refresh` (one that steps far past an episode's end without a
learner's rollouts) flies the same spare again and again, so those keep "step"
(`mjxnav.deploy.gym`) or refuse "rollout" (`mjxnav.deploy.brax_training`). Evaluation
(`mjxnav.evaluation.trials`) flies only each environment's first episode from `reset_to`,
identical in both modes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from mjxnav.config import EnvConfig
from mjxnav.sim import arena

REUSED_METRIC = "layout/spare_reused"
"""With "rollout", per step: 1 where an episode began in a spare another episode already began
in since the last refresh. The learner averages it over steps; divided by the share of steps
that end an episode, it is the share of resets into a reused spare. Not an `episode/` figure, so
evaluation's outcomes are those of "step"."""


@struct.dataclass
class Spare:
    """One environment's next episode under "rollout", drawn by `NavEnv.refresh`."""

    layout: arena.Layout  # the next episode's obstacles, start and goal
    key: jax.Array  # (2,) uint32, the key the layout was drawn from (the curriculum's level)
    slot: jax.Array  # () int32, the curriculum's buffer slot it replays; -1 for a fresh layout
    used: jax.Array  # () bool, an episode has begun in it since it was drawn


class EveryStep:
    """"step": a fresh layout for every environment at every step; no state."""

    refreshes = False
    """Whether a learner must call `NavEnv.refresh` once per rollout."""

    def draw(self, sample, curriculum, levels, key: jax.Array) -> tuple:
        return ()

    def start(self, sample, curriculum, levels, key: jax.Array) -> tuple:
        return ()

    def next_layout(self, sample, curriculum, levels, spare, key: jax.Array, done, success):
        """(curriculum state, spare, the layout a reset starts, whether it reuses a spare):
        the curriculum's key of `key` (2,) drawn now, for every environment."""
        levels, key = curriculum.next_key(levels, key, done, success)
        return levels, spare, sample(key), None

    def metrics(self, reused) -> dict:
        return {}


class PerRollout:
    """"rollout": the `Spare` of the module docstring."""

    refreshes = True

    def draw(self, sample, curriculum, levels, key: jax.Array) -> Spare:
        """A fresh spare: the curriculum's choice of level for `key` (2,), and its layout."""
        spare_key, slot = curriculum.choose(levels, key)
        return Spare(layout=sample(spare_key), key=jnp.asarray(spare_key, jnp.uint32),
                     slot=jnp.asarray(slot, jnp.int32), used=jnp.bool_(False))

    def start(self, sample, curriculum, levels, key: jax.Array) -> Spare:
        """The spare of a reset from `key` (2,), the reset's own key: `draw` of a key folded
        from it."""
        return self.draw(sample, curriculum, levels, jax.random.fold_in(key, 1))

    def next_layout(self, sample, curriculum, levels, spare: Spare, key: jax.Array, done,
                    success):
        """As `EveryStep.next_layout`, drawing nothing: where `done`, the ended episode is
        recorded and the next one begins in the spare."""
        levels = curriculum.adopt(levels, spare.key, spare.slot, spare.used, done, success)
        reused = done & spare.used
        return levels, spare.replace(used=spare.used | done), spare.layout, reused

    def metrics(self, reused) -> dict:
        return {REUSED_METRIC: jnp.asarray(reused, jnp.float32)}


def stage(config: EnvConfig) -> EveryStep | PerRollout:
    """The layout draw of a config: `PerRollout()` for "rollout", else `EveryStep()`."""
    return PerRollout() if config.layout_draw == "rollout" else EveryStep()
