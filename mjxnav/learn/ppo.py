"""The PPO trainer: `make_train(config, env) -> Trainer`, one pure function per granularity.

An *iteration* collects `unroll_length` steps from each of `num_envs` auto-resetting
environments (`mjxnav.learn.rollout.rollout`: a `lax.scan` over a `vmap`ped `env.step`), computes
GAE advantages, then runs `num_epochs` passes of `num_minibatches` Adam updates over a fresh
random permutation of the flattened `T * B` batch (two nested `lax.scan`s). A *chunk* is
`iterations_per_chunk` iterations in one more `lax.scan`, compiled once by `jax.jit` with the
state donated; host work (logs, checkpoints, progress) happens between chunks. `train(key)` is the whole run as one pure
function: `jax.jit(trainer.train)` runs it, `jax.jit(jax.vmap(trainer.train))` a seed sweep.
With `actor_frozen_iterations` > 0 the first iterations zero the actor's and the log-std's
gradients before Adam (so they stay bit for bit as they started: a critic's warm-up under a
policy loaded with `TrainConfig.init_policy`).

Run length: steps_per_iteration = num_envs * unroll_length, and

    num_chunks     = ceil(total_timesteps / (steps_per_iteration * iterations_per_chunk))
    num_iterations = num_chunks * iterations_per_chunk

so `train(key)` runs the same computation as `init` followed by `num_chunks` calls of
`train_chunk`, and collects at least `total_timesteps` steps (less than one chunk more).
An env with `draw.refreshes` (NavEnv under `EnvConfig.layout_draw="rollout"`) gets
`env.refresh` at the start of every rollout, so its auto-resets draw their layouts then.

The environment contract (mjxnav.NavEnv and tests/toy_env.py): the env auto-resets itself; on
a step that ends an episode `done == 1`, `obs` is the next episode's first observation and
`info["final_obs"]` the observation before the reset (equal to `obs` on other steps);
`info["truncation"] == 1` when the episode hit its step limit; termination is
`done * (1 - truncation)`. `metrics` holds `reward/<term>` per step, `episode/done` and
`episode/<name>` valid where `episode/done == 1`.

Metrics of an iteration (float32 scalars; `chunk` and `train` stack them per iteration):

- `ppo/loss`, `ppo/policy_loss`, `ppo/value_loss`, `ppo/entropy`, `ppo/approx_kl`,
  `ppo/clip_fraction`: `losses.ppo_loss`'s figures, averaged over the epochs x minibatches
  updates; `ppo/grad_norm`: the global gradient norm before clipping, same average;
- `ppo/explained_variance` of the rollout's values for its GAE returns; `ppo/policy_std`: the
  mean policy std after the updates;
- `rollout/reward`, `rollout/value`: mean per-step reward and V(obs) of the rollout;
- the env's metrics, aggregated by `aggregate_env_metrics`: `reward/*` per-step means,
  `episode/*` means over the episodes that ended in the rollout, `episode/count`;
- `nan`: 1.0 if a loss or a parameter became non-finite in this iteration, else 0.0.

Data parallelism: with `axis_name`, `init`, `iteration`, `chunk` and `train` must run inside a
mapping over that axis (`shard_map` over devices, as `make_parallel_train` does, or `vmap` in
tests) with the same key on every member. `num_envs` stays the *global* count: member m steps
the m-th block of `num_envs / axis_size` environments. Environment i is reset from the i-th key
of one global split and its action noise is keyed by i, and `rng` is the same on every member,
so with full-batch updates (num_minibatches = 1) a run on N devices computes the same updates as
on one, up to the order of floating-point sums; with minibatches each member shuffles its own
samples. Gradients and loss metrics are `pmean`ed, episode figures summed over members before
dividing, so every member keeps identical parameters and reports the global figures. Under
`shard_map`, `env_state` is split along the axis and everything else replicated.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from brax.envs.base import Env, State
from flax import struct
from jax.experimental import multihost_utils
from jax.experimental.shard_map import shard_map
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from mjxnav.config import ConfigError, PPOConfig, TrainConfig
from mjxnav.learn import constraint as constraint_lib
from mjxnav.learn import rollout as rollout_lib
from mjxnav.learn.losses import (
    Batch,
    LossSettings,
    compute_gae,
    explained_variance,
    ppo_loss,
)
from mjxnav.learn.networks import (
    Networks,
    Params,
    gaussian_log_prob,
    gaussian_sample,
    make_networks,
)

Metrics = dict[str, jax.Array]

MAX_ENV_STEPS = 2**31 - 1
"""`TrainState.env_steps` is int32 (jax runs without x64); make_train refuses longer runs."""


REFRESH_STREAM = 0x5EA5
"""Folded into a rollout's key for the keys of `env.refresh` (its steps' keys are its splits)."""


HYPERPARAMS = ("learning_rate", "entropy_coef", "clip_epsilon", "gae_lambda", "gamma", "value_coef")
"""PPOConfig fields that a run reads from `TrainState.hyper`, so that the members of a vmapped
sweep (`mjxnav.sweep`) can each have their own."""


@struct.dataclass
class Hyperparams:
    """Per-run PPO settings as () float32 arrays (see `HYPERPARAMS`); stacked in a sweep."""

    learning_rate: jax.Array
    """Initial Adam learning rate (the schedule's shape comes from PPOConfig.lr_schedule)."""
    entropy_coef: jax.Array
    clip_epsilon: jax.Array
    gae_lambda: jax.Array
    gamma: jax.Array
    value_coef: jax.Array

    @classmethod
    def create(cls, ppo: PPOConfig, **overrides) -> "Hyperparams":
        """The values of `ppo`, with any of `HYPERPARAMS` replaced by `overrides`."""
        unknown = set(overrides) - set(HYPERPARAMS)
        if unknown:
            raise ConfigError(f"hyperparameters must be among {', '.join(HYPERPARAMS)} "
                              f"(got {', '.join(sorted(unknown))})")
        return cls(**{k: jnp.asarray(overrides.get(k, getattr(ppo, k)), jnp.float32)
                      for k in HYPERPARAMS})


@struct.dataclass
class TrainState:
    """Everything a run carries from one iteration to the next; a checkpoint saves it whole."""

    params: Params
    """Actor, critic and log-std parameters (identical on every data-parallel member)."""
    opt_state: optax.OptState
    """Adam moments (and step count) for `params`, same tree as params plus a () int32 count."""
    env_state: State
    """Batched brax env state of this member: every leaf (B, ...), B = num_envs / axis_size."""
    rng: jax.Array
    """Key of this member for action noise and minibatch permutations: (2,) uint32, or a typed
    () key when `init` was given one."""
    iteration: jax.Array
    """() int32 PPO iterations done."""
    env_steps: jax.Array
    """() int32 environment steps collected over all members (exact below MAX_ENV_STEPS)."""
    hyper: Hyperparams
    """The run's `HYPERPARAMS` (`PPOConfig`'s values unless `init` was given others)."""
    constraint: constraint_lib.CollisionConstraint | None = None
    """The collision budget's multiplier (`mjxnav.learn.constraint`); None (no leaf) when
    `PPOConfig.collision_budget` is off, so checkpoints of runs without it are unchanged."""


@struct.dataclass
class Transition:
    """One rollout of this member, every leaf [T, B, ...] (T = unroll_length)."""

    obs: jax.Array
    """(T, B, obs_size) observation the action was chosen from."""
    actions: jax.Array
    """(T, B, A) raw Gaussian sample u (the env received clip(u, -1, 1))."""
    log_probs: jax.Array
    """(T, B) log pi_old(u | obs)."""
    rewards: jax.Array
    """(T, B) reward of the step."""
    dones: jax.Array
    """(T, B) 1.0 where the episode ended at this step (termination or truncation)."""
    truncations: jax.Array
    """(T, B) 1.0 where it ended by reaching the step limit."""
    values: jax.Array
    """(T, B) V(obs)."""
    next_values: jax.Array
    """(T, B) V(final_obs): the true successor's value, before any auto-reset."""
    critic_obs: jax.Array | None = None
    """(T, B, critic_input_size) the critic's input with a privileged critic, else None."""


@dataclasses.dataclass(frozen=True)
class Trainer:
    """The pure functions of one training configuration, built by `make_train`."""

    config: TrainConfig
    networks: Networks
    """Actor-critic: `networks.act(state.params, obs, key, deterministic)` for evaluation."""
    optimizer: optax.GradientTransformation
    """Adam (eps 1e-5) after global-norm clipping when max_grad_norm > 0."""
    steps_per_iteration: int
    """num_envs * unroll_length, over all data-parallel members."""
    num_chunks: int
    """Chunks of a full run:
    ceil(total_timesteps / (steps_per_iteration * iterations_per_chunk))."""
    num_iterations: int
    """Iterations of a full run: num_chunks * iterations_per_chunk."""
    init: Callable[..., TrainState]
    """init(key, hyper=None) -> TrainState: fresh parameters, optimizer state and reset
    environments; `hyper` (a `Hyperparams`) defaults to the config's values.
    Jitted, so that no two leaves share a buffer (an eager reset returns obs and
    info["final_obs"] as one array, which a donating call rejects); it still maps and nests."""
    iteration: Callable[[TrainState], tuple[TrainState, Metrics]]
    """iteration(state) -> (state, metrics): one rollout and its updates; metrics are () scalars."""
    chunk: Callable[[TrainState], tuple[TrainState, Metrics]]
    """chunk(state) -> (state, metrics): iterations_per_chunk iterations; metrics stacked
    per iteration, each (iterations_per_chunk,). Pure, not jitted (map it for data parallelism)."""
    train_chunk: Callable[[TrainState], tuple[TrainState, Metrics]]
    """jax.jit(chunk) with the state donated: the single-device entry point of the host loop.
    The state passed in is consumed; use the returned one."""
    train: Callable[..., tuple[TrainState, Metrics]]
    """train(key, hyper=None) -> (state, metrics): the whole run, metrics stacked, each (num_iterations,).
    Pure, not jitted."""
    to_host: Callable[[TrainState], TrainState] = lambda state: state
    """The state with every leaf fully on this host (for checkpoints and evaluation)."""
    to_device: Callable[[TrainState], TrainState] = lambda state: state
    """A host state (e.g. a loaded checkpoint) placed as `train_chunk` expects it."""
    num_devices: int = 1
    """Devices the environments are split over."""


def _strong_types(tree):
    """Every leaf cast to its own dtype: drops weak types, which would make the state returned
    by a chunk differ in type from the one passed in and recompile the next call. Typed PRNG
    keys, never weak, pass through."""
    def strong(x):
        return x if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x.astype(x.dtype)
    return jax.tree.map(strong, tree)


def make_optimizer(ppo: PPOConfig, num_updates: int | None = None) -> optax.GradientTransformation:
    """Adam with eps 1e-5, after global-norm clipping if enabled. The learning rate is constant,
    or with `lr_schedule="linear"` decays linearly to 0 over `num_updates` Adam steps (the step
    count lives in the optimizer state, so a resumed run continues the schedule exactly)."""
    lr = ppo.learning_rate
    if ppo.lr_schedule == "linear":
        if not num_updates:
            raise ConfigError("ppo.lr_schedule='linear' needs the run's number of updates")
        lr = optax.linear_schedule(ppo.learning_rate, 0.0, num_updates)
    adam = optax.adam(lr, eps=1e-5)
    if ppo.max_grad_norm > 0:
        return optax.chain(optax.clip_by_global_norm(ppo.max_grad_norm), adam)
    return adam


def aggregate_env_metrics(env_metrics: Metrics, axis_name: str | None = None) -> Metrics:
    """Summaries of per-step env metrics, each [T, B], over a rollout (and over members).

    - `reward/*` and any other key: the mean over every step;
    - `episode/*`: the mean over the episodes that ended in the rollout,
      sum(v * done) / max(sum(done), 1) with done = `episode/done` (0 when none ended);
    - `episode/count`: the number of episodes that ended, sum(done); `episode/done` itself is
      replaced by it.
    """
    def total(x):
        s = jnp.sum(x)
        return s if axis_name is None else jax.lax.psum(s, axis_name)

    def mean(x):
        m = jnp.mean(x)
        return m if axis_name is None else jax.lax.pmean(m, axis_name)

    done = env_metrics["episode/done"]
    count = total(done)
    out = {"episode/count": count}
    for name, value in env_metrics.items():
        if name == "episode/done":
            continue
        if name.startswith("episode/"):
            out[name] = total(value * done) / jnp.maximum(count, 1.0)
        else:
            out[name] = mean(value)
    return out


def make_train(config: TrainConfig, env: Env, axis_name: str | None = None) -> Trainer:
    """Build the trainer of `config.ppo` on `env` (an auto-resetting brax Env, see the module doc).

    Raises ValueError for an invalid PPOConfig or a run longer than MAX_ENV_STEPS.
    """
    ppo = config.ppo
    obs_size = int(env.observation_size)
    if ppo.privileged_critic and not hasattr(env, "privileged_size"):
        raise ConfigError("ppo.privileged_critic needs an env with info['privileged'] "
                          "(privileged_size); this one has none")
    critic_size = obs_size + (int(env.privileged_size) if ppo.privileged_critic else 0)
    # NavEnv says where the ranges lie (the conv and min-pool encoders need it); a toy env has none.
    networks = make_networks(obs_size, int(env.action_size), ppo, critic_size,
                             getattr(env, "obs_layout", None))
    steps_per_iteration = ppo.num_envs * ppo.unroll_length
    steps_per_chunk = steps_per_iteration * config.iterations_per_chunk
    num_chunks = math.ceil(ppo.total_timesteps / steps_per_chunk)
    num_iterations = num_chunks * config.iterations_per_chunk
    optimizer = make_optimizer(ppo, num_iterations * ppo.num_epochs * ppo.num_minibatches)
    if num_iterations * steps_per_iteration > MAX_ENV_STEPS:
        raise ConfigError(
            f"ppo.total_timesteps must be at most {MAX_ENV_STEPS} after rounding up to whole "
            f"chunks of {steps_per_chunk} steps (got {ppo.total_timesteps})"
        )

    # An env that draws its auto-resets' layouts once per rollout (NavEnv under
    # EnvConfig.layout_draw="rollout", `mjxnav.task.autoreset`) has them drawn as each begins.
    refreshes = bool(getattr(getattr(env, "draw", None), "refreshes", False))

    def axis_size() -> int:
        return 1 if axis_name is None else jax.lax.axis_size(axis_name)

    def member_envs(local: int) -> jax.Array:
        """Global indices (local,) of this member's environments: member m holds the m-th block."""
        offset = 0 if axis_name is None else jax.lax.axis_index(axis_name) * local
        return offset + jnp.arange(local)

    def pmean(tree):
        return tree if axis_name is None else jax.lax.pmean(tree, axis_name)

    def critic_input(obs: jax.Array, privileged: jax.Array | None) -> jax.Array:
        return jnp.concatenate([obs, privileged], axis=-1) if ppo.privileged_critic else obs

    def init(key: jax.Array, hyper: Hyperparams | None = None) -> TrainState:
        param_key, env_key, rng = jax.random.split(key, 3)
        members = axis_size()
        if ppo.num_envs % members:
            raise ConfigError(f"ppo.num_envs must be a multiple of the {members} data-parallel "
                             f"members (got {ppo.num_envs})")
        params = networks.init(param_key)
        # Environment i is reset from the i-th key of one global split, whatever the number of
        # members, so a run on several devices sees the same environments as on one.
        env_keys = jax.random.split(env_key, ppo.num_envs)[member_envs(ppo.num_envs // members)]
        env_state = _strong_types(jax.vmap(env.reset)(env_keys))
        return TrainState(
            params=params,
            opt_state=optimizer.init(params),
            env_state=env_state,
            rng=rng,
            iteration=jnp.zeros((), jnp.int32),
            env_steps=jnp.zeros((), jnp.int32),
            hyper=Hyperparams.create(ppo) if hyper is None else _strong_types(hyper),
            constraint=constraint_lib.init(ppo),
        )

    def rollout(params: Params, env_state: State, key: jax.Array,
                constraint: constraint_lib.CollisionConstraint | None = None
                ) -> tuple[State, Transition, Metrics]:
        """unroll_length steps of every env; env metrics come back per step, each [T, B].
        With a collision budget, each step's reward is charged the multiplier on a collision."""

        env_ids = member_envs(env_state.obs.shape[0])
        if refreshes:
            # Keyed by the global index, as the action noise: identical on 1 or N devices.
            refresh_keys = jax.vmap(jax.random.fold_in, (None, 0))(
                jax.random.fold_in(key, REFRESH_STREAM), env_ids)
            env_state = _strong_types(jax.vmap(env.refresh)(env_state, refresh_keys))

        def policy(state: State, step_key: jax.Array, carry):
            mean, std = networks.policy(params, state.obs)
            # Per-environment noise keyed by the global index: identical on 1 or N devices.
            env_keys = jax.vmap(jax.random.fold_in, (None, 0))(step_key, env_ids)
            u = jax.vmap(gaussian_sample)(env_keys, mean, std)
            return jnp.clip(u, -1.0, 1.0), carry, (u, mean, std)

        def record(step: rollout_lib.Step):
            state, next_state = step.state, step.next_state
            u, mean, std = step.extras
            info = next_state.info
            critic_obs = critic_input(state.obs, state.info.get("privileged"))
            next_critic_obs = critic_input(info["final_obs"], info.get("final_privileged"))
            transition = Transition(
                obs=state.obs,
                actions=u,
                log_probs=gaussian_log_prob(mean, std, u),
                rewards=constraint_lib.penalize(
                    next_state.reward, next_state.metrics.get(constraint_lib.COLLISION_METRIC, 0.0),
                    constraint),
                dones=next_state.done,
                truncations=next_state.info["truncation"],
                values=networks.value(params, critic_obs),
                next_values=networks.value(params, next_critic_obs),
                critic_obs=critic_obs if ppo.privileged_critic else None,
            )
            return transition, next_state.metrics

        unroll = rollout_lib.rollout(lambda s, a: _strong_types(jax.vmap(env.step)(s, a)), policy,
                                     env_state, key, ppo.unroll_length, record=record)
        transitions, env_metrics = unroll.records
        return unroll.state, transitions, env_metrics

    def update_minibatch(carry, minibatch: Batch, hyper: Hyperparams, train_actor: jax.Array):
        params, opt_state = carry
        # The loss reads the run's own clip, value and entropy weights (traced in a sweep).
        loss_config = LossSettings.of(ppo, clip_epsilon=hyper.clip_epsilon,
                                      value_coef=hyper.value_coef, entropy_coef=hyper.entropy_coef)
        grads, metrics = jax.grad(ppo_loss, has_aux=True)(
            params, networks, minibatch, loss_config, axis_name)
        grads = pmean(grads)
        if ppo.actor_frozen_iterations:  # the critic's warm-up: Adam never sees an actor gradient
            keep = train_actor.astype(jnp.float32)
            grads = grads.replace(actor=jax.tree.map(lambda g: g * keep, grads.actor),
                                  log_std=grads.log_std * keep)
        metrics = pmean(metrics)
        metrics["grad_norm"] = optax.global_norm(grads)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        # The optimizer steps at the config's learning rate; the run's own is a ratio of it
        # (exactly 1 unless a sweep member changed it).
        scale = hyper.learning_rate / jnp.float32(ppo.learning_rate)
        updates = jax.tree.map(lambda u: u * scale, updates)
        return (optax.apply_updates(params, updates), opt_state), metrics

    def update_epoch(carry, key: jax.Array, batch: Batch, hyper: Hyperparams,
                     train_actor: jax.Array):
        """One pass over the [N] batch in num_minibatches minibatches of a random permutation."""
        n = batch.advantages.shape[0]
        if n % ppo.num_minibatches:
            raise ConfigError(f"ppo.num_minibatches must divide the {n} samples of each member "
                             f"(got {ppo.num_minibatches})")
        permutation = jax.random.permutation(key, n)
        minibatches = jax.tree.map(
            lambda x: x[permutation].reshape(ppo.num_minibatches, n // ppo.num_minibatches,
                                             *x.shape[1:]),
            batch,
        )
        return jax.lax.scan(lambda c, mb: update_minibatch(c, mb, hyper, train_actor), carry,
                            minibatches)

    def iteration(state: TrainState) -> tuple[TrainState, Metrics]:
        rng, rollout_key, update_key = jax.random.split(state.rng, 3)
        if state.constraint is not None and constraint_lib.COLLISION_METRIC not in state.env_state.metrics:
            raise ConfigError("ppo.collision_budget needs an env whose metrics hold "
                              f"{constraint_lib.COLLISION_METRIC!r}")
        env_state, traj, env_metrics = rollout(state.params, state.env_state, rollout_key,
                                               state.constraint)

        terminations = traj.dones * (1.0 - traj.truncations)
        # The barrier keeps XLA from folding the settings into constants when a whole run is
        # one program (`train`): folded, they round differently than the same values passed in,
        # and `train` would drift from `init` + `train_chunk`.
        hyper = jax.lax.optimization_barrier(state.hyper)
        advantages, returns = compute_gae(traj.rewards, traj.values, traj.next_values,
                                          terminations, traj.dones, hyper.gamma, hyper.gae_lambda)
        batch = jax.tree.map(
            lambda x: x.reshape(-1, *x.shape[2:]),
            Batch(obs=traj.obs, actions=traj.actions, log_probs=traj.log_probs,
                  values=traj.values, advantages=advantages, returns=returns,
                  critic_obs=traj.critic_obs),
        )

        epoch_keys = jax.random.split(update_key, ppo.num_epochs)
        train_actor = state.iteration >= ppo.actor_frozen_iterations
        (params, opt_state), update_metrics = jax.lax.scan(
            lambda carry, key: update_epoch(carry, key, batch, hyper, train_actor),
            (state.params, state.opt_state), epoch_keys,
        )

        finite = jnp.all(jnp.isfinite(update_metrics["loss"]))
        for leaf in jax.tree.leaves(params):
            finite &= jnp.all(jnp.isfinite(leaf))
        nan = 1.0 - finite.astype(jnp.float32)
        if axis_name is not None:
            nan = jax.lax.pmax(nan, axis_name)

        metrics = {f"ppo/{k}": jnp.mean(v) for k, v in update_metrics.items()}
        metrics["ppo/explained_variance"] = explained_variance(traj.values, returns, axis_name)
        metrics["ppo/policy_std"] = jnp.mean(networks.std(params))
        metrics["rollout/reward"] = pmean(jnp.mean(traj.rewards))
        metrics["rollout/value"] = pmean(jnp.mean(traj.values))
        metrics.update(aggregate_env_metrics(env_metrics, axis_name))
        metrics["nan"] = nan
        constraint = constraint_lib.update(state.constraint,
                                           metrics[constraint_lib.COLLISION_METRIC]
                                           if state.constraint is not None else None, ppo)
        if constraint is not None:
            metrics["constraint/multiplier"] = state.constraint.multiplier

        new_state = TrainState(
            params=params,
            opt_state=opt_state,
            env_state=env_state,
            rng=rng,
            iteration=state.iteration + 1,
            env_steps=state.env_steps + steps_per_iteration,
            hyper=hyper,
            constraint=constraint,
        )
        return new_state, metrics

    def run_iterations(state: TrainState, length: int) -> tuple[TrainState, Metrics]:
        return jax.lax.scan(lambda s, _: iteration(s), state, None, length=length)

    def chunk(state: TrainState) -> tuple[TrainState, Metrics]:
        return run_iterations(state, config.iterations_per_chunk)

    def train(key: jax.Array, hyper: Hyperparams | None = None) -> tuple[TrainState, Metrics]:
        return run_iterations(init(key, hyper), num_iterations)

    return Trainer(
        config=config,
        networks=networks,
        optimizer=optimizer,
        steps_per_iteration=steps_per_iteration,
        num_chunks=num_chunks,
        num_iterations=num_iterations,
        init=jax.jit(init),
        iteration=iteration,
        chunk=chunk,
        train_chunk=jax.jit(chunk, donate_argnums=0),
        train=train,
    )


def state_partition(axis: str, ppo: PPOConfig | None = None) -> TrainState:
    """PartitionSpecs of a data-parallel TrainState of `ppo`: env_state split along `axis`, the
    rest replicated."""

    constraint = P() if ppo is not None and constraint_lib.enabled(ppo) else None
    return TrainState(params=P(), opt_state=P(), env_state=P(axis), rng=P(), iteration=P(),
                      env_steps=P(), hyper=P(), constraint=constraint)


def make_parallel_train(config: TrainConfig, env: Env, devices=None, axis: str = "data") -> Trainer:
    """A Trainer whose environments are split over `devices` (default: every device JAX sees,
    across hosts after `jax.distributed.initialize()`), gradients averaged over them.

    `init` and `train_chunk` are `shard_map`s of the single-program functions over a 1-D mesh;
    `to_host` gathers a state onto this host (all processes must call it together), `to_device`
    shards a host state back. One device gives the plain `make_train` trainer.
    """
    devices = list(jax.devices() if devices is None else devices)
    if len(devices) == 1 and jax.process_count() == 1:
        return make_train(config, env)

    if config.ppo.num_envs % len(devices):
        raise ConfigError(f"ppo.num_envs must be a multiple of the {len(devices)} devices "
                          f"(got {config.ppo.num_envs})")
    base = make_train(config, env, axis_name=axis)
    mesh = Mesh(np.asarray(devices), (axis,))
    spec = state_partition(axis, config.ppo)
    init = jax.jit(_shard_map(base.init, mesh, in_specs=P(), out_specs=spec))
    chunk = _shard_map(base.chunk, mesh, in_specs=(spec,), out_specs=(spec, P()))
    train = _shard_map(base.train, mesh, in_specs=P(), out_specs=(spec, P()))
    is_spec = lambda x: isinstance(x, P)  # noqa: E731

    def to_device(state: TrainState) -> TrainState:
        def place(spec_leaf, subtree):
            sharding = NamedSharding(mesh, spec_leaf)

            def put(x):
                x = np.asarray(x)
                return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

            return jax.tree.map(put, subtree)

        return jax.tree.map(place, spec, state, is_leaf=is_spec)

    def to_host(state: TrainState) -> TrainState:
        if jax.process_count() > 1:
            return multihost_utils.process_allgather(state, tiled=True)
        return jax.device_get(state)

    return dataclasses.replace(
        base, init=init, chunk=chunk, train_chunk=jax.jit(chunk, donate_argnums=0), train=train,
        to_host=to_host, to_device=to_device, num_devices=len(devices))


def _shard_map(f, mesh, in_specs, out_specs):
    """`shard_map` without replication checking, across jax versions.

    The trainer averages gradients itself with `pmean`, as under `pmap` or `vmap`. With the
    checker on, differentiating with respect to replicated parameters would already sum the
    gradients over devices (the transpose of the implicit broadcast) and they would come out
    scaled by the device count.
    """
    if hasattr(jax, "shard_map"):
        return jax.shard_map(f, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_vma=False)

    return shard_map(f, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_rep=False)
