"""A curriculum over layouts: prioritized level replay (PLR) over the procedural generator.

A layout is a pure function of a key (`mjxnav.sim.arena.sampler`), so a "level" is a key. With
`EnvConfig.curriculum` on, every environment keeps a small buffer of the keys of layouts it has
flown, each with a score and the episode count at which it was last drawn, and on every reset
replays a buffered layout with probability `replay_prob`, else draws a fresh one. This follows
Jiang, Grefenstette and Rocktaschel 2021, "Prioritized Level Replay" (ICML; arXiv:2010.03934):

- rank prioritization (their Eq. 1): the filled slots ranked by score, highest first, weigh
  h_i = 1 / rank_i, and P_S(i) = h_i ** (1 / beta) / sum_j h_j ** (1 / beta), beta =
  `temperature` (ties rank by slot, as their reference implementation's argsort does);
- staleness (their Eq. 2): P_C(i) = (c - C_i) / sum_j (c - C_j), c the episodes begun in this
  environment and C_i the count when level i was last drawn;
- P_replay = (1 - rho) P_S + rho P_C, rho = `staleness_weight`.

With an unbounded generator the buffer has a fixed size and a fresh level enters it only if it
scores at least the buffer's lowest (or a slot is empty), and the replay decision is a coin of
fixed probability: the "robust PLR" form of Jiang, Dennis, Parker-Holder, Foerster, Grefenstette
and Rocktaschel 2021, "Replay-Guided Adversarial Environment Design" (NeurIPS;
arXiv:2110.02439).

Score: PLR scores a level by its mean positive value loss; a step of the environment does not
see the critic, so this uses a failure-based regret proxy instead: an episode scores 1 if it did
not succeed (a collision, or the time limit away from the goal) and 0 if it did. A fresh level
enters with its episode's score; a replayed level's score moves toward the new one,
score <- (1 - a) score + a new, a = `score_ema` (the reference implementation's
`level_replay_alpha`), so a level failed once and then flown stays above the levels never
failed until it is flown again. When the buffer is full, a fresh level scoring at least the lowest
replaces the one of lowest score, the stalest among ties (so a buffer of failures still takes
in new failures).

The buffer is per environment (vmapped with it; no cross-environment or host traffic), not one
global buffer as in PLR. Evaluation's `NavEnv.reset_to` layouts are not keys: their episodes
never enter a buffer, and a curriculum never changes an episode in progress.

With `EnvConfig.layout_draw="rollout"` (`mjxnav.task.autoreset`) the ended episode is recorded
on the step it ends, as always, but the next level is chosen earlier, at `NavEnv.refresh`
(`choose`, from the buffer as it is then), and adopted when an episode begins in it (`adopt`).
An environment that ends a second episode before the next refresh flies that level again,
unkeyed (it neither enters nor updates the buffer).

`stage(config)` chooses at build time: `Fresh` (off: every layout fresh, no state, the program
of the environment before the curriculum) or `Replay`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from mjxnav.config import CurriculumConfig

METRICS = ("curriculum/replay_fraction", "curriculum/mean_score", "curriculum/filled")
"""Per-step metrics with the curriculum on (averaged over steps and environments by the learner):
whether the running episode replays a buffered layout (so the share of steps spent in replays),
the mean score of the filled slots, and the share of slots filled."""


@struct.dataclass
class Levels:
    """One environment's buffer of layout keys and the running episode's level (K slots)."""

    keys: jax.Array  # (K, 2) uint32, the buffered layouts' keys
    scores: jax.Array  # (K,) float32, each buffered layout's score in [0, 1]
    last_drawn: jax.Array  # (K,) int32, `episodes` when each was last drawn (PLR's C_i)
    filled: jax.Array  # (K,) bool, the slot holds a layout
    episodes: jax.Array  # () int32, episodes begun in this environment (PLR's c)
    key: jax.Array  # (2,) uint32, the running episode's layout key
    slot: jax.Array  # () int32, the slot the running episode replays; -1 for a fresh layout
    keyed: jax.Array  # () bool, the running layout is `key`'s (False after `reset_to`)
    replay_prob: jax.Array  # () float32, the replay probability (per member in a sweep)


def empty(config: CurriculumConfig, key: jax.Array, keyed) -> Levels:
    """An empty buffer, the running episode in the layout of `key` (2,) if `keyed`."""
    k = config.buffer_size
    return Levels(keys=jnp.zeros((k, 2), jnp.uint32), scores=jnp.zeros(k, jnp.float32),
                  last_drawn=jnp.zeros(k, jnp.int32), filled=jnp.zeros(k, bool),
                  episodes=jnp.ones((), jnp.int32), key=jnp.asarray(key, jnp.uint32),
                  slot=-jnp.ones((), jnp.int32), keyed=jnp.asarray(keyed, bool),
                  replay_prob=jnp.float32(config.replay_prob))


def rank_weights(scores: jax.Array, filled: jax.Array, temperature: float) -> jax.Array:
    """PLR's P_S (K,): (1 / rank) ** (1 / temperature) over the filled slots, normalized (rank
    1 the highest score; ties by slot); 0 for empty slots, all 0 if none is filled."""
    order = jnp.argsort(jnp.where(filled, -scores, jnp.inf), stable=True)
    rank = jnp.zeros_like(order).at[order].set(jnp.arange(1, scores.shape[0] + 1))
    # In logs, so that a small temperature does not underflow every weight but the first.
    logits = jnp.where(filled, -jnp.log(rank.astype(jnp.float32)) / temperature, -jnp.inf)
    return jnp.where(filled.any(), jax.nn.softmax(logits), 0.0)


def staleness_weights(last_drawn: jax.Array, filled: jax.Array, episodes: jax.Array) -> jax.Array:
    """PLR's P_C (K,): (c - C_i) / sum_j (c - C_j) over the filled slots, c = `episodes`;
    uniform over them if every one was drawn just now, all 0 if none is filled."""
    age = jnp.where(filled, (episodes - last_drawn).astype(jnp.float32), 0.0)
    total = age.sum()
    uniform = filled / jnp.maximum(filled.sum(), 1)
    return jnp.where(total > 0, age / jnp.where(total > 0, total, 1.0), uniform)


def replay_distribution(config: CurriculumConfig, levels: Levels) -> jax.Array:
    """P_replay (K,) = (1 - rho) P_S + rho P_C; 0 on empty slots."""
    rho = config.staleness_weight
    return ((1 - rho) * rank_weights(levels.scores, levels.filled, config.temperature)
            + rho * staleness_weights(levels.last_drawn, levels.filled, levels.episodes))


def record(config: CurriculumConfig, levels: Levels, score: jax.Array) -> Levels:
    """The buffer after the running episode ended with `score` (): a replayed level's score moves
    toward it; a fresh keyed level takes the first empty slot, or else replaces the lowest-scoring
    (stalest among ties) if it scores at least as high (so recent failures displace old ones)."""
    score = jnp.asarray(score, jnp.float32)
    k = config.buffer_size
    empty_slot = jnp.argmin(levels.filled)  # the first empty one, if any
    lowest_score = jnp.min(jnp.where(levels.filled, levels.scores, jnp.inf))
    ties = levels.filled & (levels.scores == lowest_score)
    lowest = jnp.argmin(jnp.where(ties, levels.last_drawn, jnp.iinfo(jnp.int32).max))
    has_room = ~levels.filled.all()
    target = jnp.where(has_room, empty_slot, lowest)
    enters = levels.keyed & (levels.slot < 0) & (has_room | (score >= levels.scores[lowest]))
    replayed = levels.slot >= 0
    slot = jnp.where(replayed, levels.slot, target)
    blended = (1 - config.score_ema) * levels.scores[slot] + config.score_ema * score
    new_score = jnp.where(replayed, blended, score)
    write = (replayed | enters) & (jnp.arange(k) == slot)
    return levels.replace(
        keys=jnp.where((write & ~replayed)[:, None], levels.key, levels.keys),
        scores=jnp.where(write, new_score, levels.scores),
        last_drawn=jnp.where(write & ~replayed, levels.episodes, levels.last_drawn),
        filled=levels.filled | write,
    )


def _choice(config: CurriculumConfig, levels: Levels, key: jax.Array):
    """(replay () bool, slot () int32): the coin of `replay_prob` (False with no filled slot)
    and the slot `replay_distribution` draws, both from `key` (2,)."""
    k_coin, k_slot = jax.random.split(key)
    probs = replay_distribution(config, levels)
    replay = (jax.random.uniform(k_coin) < levels.replay_prob) & levels.filled.any()
    return replay, jax.random.categorical(k_slot, jnp.log(probs))


def choose(config: CurriculumConfig, levels: Levels, key: jax.Array, fresh_key: jax.Array
           ) -> tuple[jax.Array, jax.Array]:
    """(key (2,), slot () int32) of the level `draw` would pick, the buffer left as it is: a
    buffered key and its slot with probability `replay_prob`, else `fresh_key` and -1."""
    replay, slot = _choice(config, levels, key)
    return (jnp.where(replay, levels.keys[slot], jnp.asarray(fresh_key, jnp.uint32)),
            jnp.where(replay, slot, -1).astype(jnp.int32))


def adopt(config: CurriculumConfig, levels: Levels, key: jax.Array, slot: jax.Array, reused,
          score) -> Levels:
    """The buffer after the running episode ended with `score` () and the next one began in
    the level `key` (2,) that `choose` picked earlier (`slot`, -1 for a fresh one). A slot that
    holds another key by now (`record` put a fresh level there) makes the level a fresh one; a
    `reused` level (one an episode began in since it was chosen) flies unkeyed: it neither
    enters nor updates the buffer."""
    recorded = record(config, levels, score)
    held = (slot >= 0) & recorded.filled[slot] & jnp.all(recorded.keys[slot] == key)
    slot = jnp.where(held & ~reused, slot, -1).astype(jnp.int32)
    episodes = recorded.episodes + 1
    return recorded.replace(
        key=jnp.asarray(key, jnp.uint32), slot=slot, keyed=~jnp.asarray(reused, bool),
        episodes=episodes,
        last_drawn=jnp.where((slot >= 0) & (jnp.arange(config.buffer_size) == slot), episodes,
                             recorded.last_drawn),
    )


def draw(config: CurriculumConfig, levels: Levels, key: jax.Array, fresh_key: jax.Array
         ) -> Levels:
    """The next episode's level: with probability `replay_prob` (and a filled slot) a buffered
    key drawn from `replay_distribution`, else `fresh_key` (2,); `key` (2,) draws the choice."""
    replay, slot = _choice(config, levels, key)
    episodes = levels.episodes + 1
    return levels.replace(
        key=jnp.where(replay, levels.keys[slot], jnp.asarray(fresh_key, jnp.uint32)),
        slot=jnp.where(replay, slot, -1).astype(jnp.int32),
        keyed=jnp.bool_(True),
        episodes=episodes,
        last_drawn=jnp.where(replay & (jnp.arange(config.buffer_size) == slot), episodes,
                             levels.last_drawn),
    )


class Fresh:
    """Curriculum off: every episode in a fresh layout, no state (`()`)."""

    enabled = False

    def start(self, key: jax.Array, keyed) -> tuple:
        return ()

    def next_key(self, state, fresh_key: jax.Array, done, success):
        """(state, the key of the layout a reset would start): `fresh_key` itself."""
        return state, fresh_key

    def choose(self, state, fresh_key: jax.Array):
        """(the key of the next level, its slot): `fresh_key` itself, -1."""
        return fresh_key, -jnp.ones((), jnp.int32)

    def adopt(self, state, key, slot, reused, done, success):
        return state

    def metrics(self, state) -> dict:
        return {}


class Replay:
    """Curriculum on (`CurriculumConfig.enabled`): the buffer of the module docstring."""

    enabled = True

    def __init__(self, config: CurriculumConfig):
        self.config = config

    def start(self, key: jax.Array, keyed) -> Levels:
        """An empty buffer; the running episode's layout is `key`'s (2,) if `keyed`."""
        return empty(self.config, key, keyed)

    def next_key(self, levels: Levels, fresh_key: jax.Array, done, success):
        """(levels, the key of the layout a reset would start): where `done`, the ended episode
        recorded (score 1 - success) and the next level drawn; elsewhere unchanged. The choice's
        randomness is folded from `fresh_key`, so with `replay_prob` 0 the layouts are exactly
        those of the curriculum off."""
        score = 1.0 - jnp.asarray(success, jnp.float32)
        new = draw(self.config, record(self.config, levels, score),
                   jax.random.fold_in(fresh_key, 1), fresh_key)
        levels = jax.tree_util.tree_map(lambda a, b: jnp.where(done, a, b), new, levels)
        return levels, levels.key

    def choose(self, levels: Levels, fresh_key: jax.Array):
        """(the key of the next level, its slot or -1) as `next_key` would pick them, for
        `EnvConfig.layout_draw == "rollout"`'s spare (`mjxnav.task.autoreset`); the buffer is
        unchanged until an episode begins in it (`adopt`)."""
        return choose(self.config, levels, jax.random.fold_in(fresh_key, 1), fresh_key)

    def adopt(self, levels: Levels, key, slot, reused, done, success):
        """Where `done`, the ended episode recorded (score 1 - success) and the next one begun
        in the chosen level `key`, `slot` (`adopt` above); elsewhere unchanged."""
        score = 1.0 - jnp.asarray(success, jnp.float32)
        new = adopt(self.config, levels, key, slot, reused, score)
        return jax.tree_util.tree_map(lambda a, b: jnp.where(done, a, b), new, levels)

    def metrics(self, levels: Levels) -> dict:
        filled = levels.filled.astype(jnp.float32)
        return dict(zip(METRICS, (
            (levels.slot >= 0).astype(jnp.float32),
            (levels.scores * filled).sum() / jnp.maximum(filled.sum(), 1.0),
            filled.mean(),
        )))


def stage(config: CurriculumConfig) -> Fresh | Replay:
    """The curriculum of a config: `Replay(config)` if `replay_prob` > 0, else `Fresh()`."""
    return Replay(config) if config.enabled else Fresh()
