"""Teacher-student distillation: DAgger from the privileged planner into the LiDAR-only actor.

The expert is `mjxnav.evaluation.planners.PrivilegedPlanner` (it knows the map: a cost-to-go
field planned per layout at reset); the student is the PPO actor of a training config
(`mjxnav.learn.networks.make_networks`), reading the observation a PPO policy reads. DAgger
(Ross, Gordon and Bagnell 2011, AISTATS) iteration i:

1. **Collect** (`Distiller.collect`, one jitted program): draw `episodes_per_iteration` fresh
   layouts from the training scenario (`env.scenario`, keys of `DistillConfig.seed` and i; never
   the evaluation stream of `eval_seed`), fly one episode in each for `episode_steps` steps with
   the harness of the held-out trials (`mjxnav.evaluation.trials.rollout_program`, the
   `DaggerActor` below as its `Actor`). An episode is flown by the expert with probability
   beta_i = beta_decay ** i (drawn per episode, so beta_0 = 1 is pure behaviour cloning),
   else by the student's mean action (plus `student_noise_std` Gaussian noise), and every step
   of it records (the student's observation, the expert's action at that state) and whether
   the step belongs to the episode (`Rollout.alive`: the mask stops where it ended).
2. **Store**: the samples go to slot i mod K of a fixed-size ring buffer on the device
   (`Dataset`, K = `dataset_iterations` slots of episodes x episode_steps samples with their
   alive mask), so the arrays never change shape and nothing recompiles between iterations.
3. **Fit** (`Distiller.fit`, jitted): `epochs` passes over the buffer's alive samples in a fresh
   random order, minibatches of `minibatch_size`, Adam on the masked mean squared error between
   the student's action mean and the expert's action (`bc_loss`); only the actor trains.

`run` is the host loop behind `python -m mjxnav.distill` (`mjxnav.cli.distill`): per iteration a
log line and a metrics.jsonl record (the fit's loss, the student's success / collision / timeout
on the episodes it flew, the expert's on its own), a held-out evaluation every `eval_every`
iterations (`mjxnav.evaluation.evaluate` on the config's `eval_scenario`, `eval_seed`), and at
the end a standard policy directory (`mjxnav.learn.checkpoint.save_policy`: evaluate, export and
sim2sim load it; `python -m mjxnav.train --init-policy DIR` fine-tunes it with PPO). Its
log-std is the config's initial one (`0.5 log(action_variance)`), its critic a fresh one.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from mjxnav import evaluation, io_safe, resources
from mjxnav.config import ConfigError, DistillConfig, TrainConfig, to_dict
from mjxnav.evaluation.planners import PrivilegedPlanner
from mjxnav.learn import checkpoint as ckpt
from mjxnav.learn.networks import Networks, Params, Policy, critic_input_size, make_networks
from mjxnav.sim import arena, motion
from mjxnav.task.env import NavEnv

_LAYOUT_STREAM = 0x44414747
"""Folded into the distillation seed for the training layouts' keys ("DAGG")."""


@struct.dataclass
class Mix:
    """The `DaggerActor`'s parameters for one batch of N episodes."""

    student: Params
    expert_episode: jax.Array  # (N,) bool: the expert flies this episode


@struct.dataclass
class Sample:
    """What the `DaggerActor` records per step (leaves (N, ...); stacked (T, N, ...))."""

    obs: jax.Array  # (N, obs_size) the student's observation
    label: jax.Array  # (N, 2) the expert's action at this state, in [-1, 1]
    action: jax.Array  # (N, 2) the action executed (the expert's or the student's)


@dataclasses.dataclass(frozen=True)
class DaggerActor:
    """An `mjxnav.evaluation.Actor` flying each episode by the expert or by the student (the
    `Mix`), and labelling every step with the expert's action; its carry is the expert's plan."""

    expert: PrivilegedPlanner
    networks: Networks
    noise_std: float = 0.0

    def init(self, params: Mix, layouts, obs):
        return self.expert.init(None, layouts, obs)

    def act(self, params: Mix, carry, obs, info, key):
        label, carry = self.expert.act(None, carry, obs, info, key)
        mean, _ = self.networks.policy(params.student, obs)
        if self.noise_std > 0:
            mean = mean + self.noise_std * jax.random.normal(key, mean.shape, mean.dtype)
        action = jnp.where(params.expert_episode[:, None], label, jnp.clip(mean, -1.0, 1.0))
        return action, carry, Sample(obs=obs, label=label, action=action)


@struct.dataclass
class Dataset:
    """The ring buffer of the last K iterations' samples; S = episodes x episode_steps per slot."""

    obs: jax.Array  # (K, S, obs_size)
    label: jax.Array  # (K, S, 2) the expert's actions
    alive: jax.Array  # (K, S) bool: a real sample (its step belongs to its episode)
    filled: jax.Array  # () int32: iterations stored so far; the next goes to slot filled % K

    @classmethod
    def create(cls, slots: int, samples: int, obs_size: int) -> Dataset:
        return cls(obs=jnp.zeros((slots, samples, obs_size), jnp.float32),
                   label=jnp.zeros((slots, samples, 2), jnp.float32),
                   alive=jnp.zeros((slots, samples), bool), filled=jnp.zeros((), jnp.int32))


def insert(dataset: Dataset, samples: Sample, alive: jax.Array) -> Dataset:
    """`dataset` with one iteration's samples (leaves (T, N, ...)) and alive (T, N) in the slot
    of the oldest (slot filled % K)."""
    slot = dataset.filled % dataset.alive.shape[0]

    def flat(x):
        return x.reshape(-1, *x.shape[2:])

    return dataset.replace(obs=dataset.obs.at[slot].set(flat(samples.obs)),
                           label=dataset.label.at[slot].set(flat(samples.label)),
                           alive=dataset.alive.at[slot].set(flat(alive)),
                           filled=dataset.filled + 1)


def bc_loss(networks: Networks, actor, obs: jax.Array, label: jax.Array,
            weight: jax.Array) -> jax.Array:
    """Masked mean squared error between the actor's mean at obs (B, obs_size) and label
    (B, 2), over the action's components and the samples of weight (B,) 1 (0 drops one)."""
    err = jnp.mean((networks.actor.apply(actor, obs) - label) ** 2, axis=-1)
    return jnp.sum(weight * err) / jnp.maximum(jnp.sum(weight), 1.0)


@struct.dataclass
class DistillState:
    """What the loop carries between iterations."""

    params: Params  # the student's (only `actor` trains)
    opt_state: optax.OptState  # Adam's, for params.actor
    dataset: Dataset
    iteration: jax.Array  # () int32 DAgger iterations done
    key: jax.Array  # (2,) uint32, the run's key: each iteration folds its index in


@dataclasses.dataclass(frozen=True)
class Distiller:
    """The pure functions of one distillation, built by `make_distiller`."""

    config: TrainConfig
    distill: DistillConfig
    env: NavEnv
    networks: Networks
    actor: DaggerActor
    init: Callable[[jax.Array], DistillState]
    """init(key) -> a fresh student (networks.init) and an empty dataset."""
    rollout: Callable[[DistillState], tuple[evaluation.Rollout, jax.Array]]
    """rollout(state) -> (the iteration's Rollout, its samples in `extras`; expert_episode (N,))."""
    collect: Callable[[DistillState], tuple[DistillState, dict]]
    """collect(state) -> (state with the iteration's samples stored, stats); jitted, donating."""
    fit: Callable[[DistillState], tuple[DistillState, dict]]
    """fit(state) -> (state fitted and its iteration counted, metrics); jitted, donating."""


def beta(distill: DistillConfig, iteration) -> jax.Array:
    """() float32, the share of episodes the expert flies at `iteration`: beta_decay ** i."""
    return jnp.power(jnp.float32(distill.beta_decay), jnp.asarray(iteration, jnp.float32))


def make_distiller(config: TrainConfig, distill: DistillConfig, env: NavEnv | None = None) -> Distiller:
    """The DAgger of `distill` for the student of `config` (see the module docstring). A
    one-line ConfigError for a setting the expert cannot fly (a moving scenario, the heading frame)."""
    if motion.scenario_moves(config.env.scenario):
        raise ConfigError(f"env.scenario must be static for distillation: the privileged planner "
                          f"plans on a fixed map (got {config.env.scenario!r})")
    try:
        expert = PrivilegedPlanner(env_config=config.env)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    env = env or NavEnv(config.env)
    # The critic is never trained here, but it has the shape PPO's (privileged or not) has, so
    # that the policy loads and `--init-policy` can continue from it.
    networks = make_networks(env.observation_size, env.action_size, config.ppo,
                             critic_input_size(config.env, config.ppo), obs_layout=env.obs_layout)
    actor = DaggerActor(expert, networks, float(distill.student_noise_std))
    program = evaluation.rollout_program(env, actor)
    sample_layout = arena.sampler(config.env.scenario, config.env.arena)
    episodes, steps = distill.episodes_per_iteration, config.env.episode_steps
    opt = optax.adam(distill.learning_rate)
    if distill.max_grad_norm > 0:
        opt = optax.chain(optax.clip_by_global_norm(distill.max_grad_norm), opt)

    def init(key: jax.Array) -> DistillState:
        params = networks.init(jax.random.fold_in(key, 0))
        return DistillState(params=params, opt_state=opt.init(params.actor),
                            dataset=Dataset.create(distill.dataset_iterations, episodes * steps,
                                                   env.observation_size),
                            iteration=jnp.zeros((), jnp.int32), key=key)

    def rollout(state: DistillState):
        k_layout, k_beta, k_fly = jax.random.split(
            jax.random.fold_in(jax.random.fold_in(state.key, _LAYOUT_STREAM), state.iteration), 3)
        layouts = jax.vmap(sample_layout)(jax.random.split(k_layout, episodes))
        expert_episode = jax.random.uniform(k_beta, (episodes,)) < beta(distill, state.iteration)
        return program(Mix(state.params, expert_episode), layouts, k_fly, None), expert_episode

    def collect(state: DistillState) -> tuple[DistillState, dict]:
        flown, expert_episode = rollout(state)
        dataset = insert(state.dataset, flown.extras, flown.alive)
        stats = {"beta": beta(distill, state.iteration),
                 "data/new_samples": jnp.sum(flown.alive).astype(jnp.float32),
                 "data/samples": jnp.sum(dataset.alive).astype(jnp.float32)}
        for who, mine in (("student", ~expert_episode), ("expert", expert_episode)):
            count = jnp.sum(mine).astype(jnp.float32)
            stats[f"{who}/episodes"] = count
            for name in ("success", "collision", "timeout"):
                rate = jnp.sum(jnp.where(mine, flown.outcome[name], 0.0)) / jnp.maximum(count, 1.0)
                stats[f"{who}/{name}"] = jnp.where(count > 0, rate, jnp.nan)
        return state.replace(dataset=dataset), stats

    def fit(state: DistillState) -> tuple[DistillState, dict]:
        data = state.dataset
        obs = data.obs.reshape(-1, data.obs.shape[-1])
        label = data.label.reshape(-1, 2)
        alive = data.alive.reshape(-1)
        total, batch = alive.shape[0], distill.minibatch_size
        n_alive = jnp.sum(alive).astype(jnp.int32)
        grad = jax.value_and_grad(lambda a, o, y, w: bc_loss(networks, a, o, y, w))

        def epoch(carry, key):
            # Alive samples first, in a random order; the loop stops after the last of them.
            order = jnp.argsort(jnp.where(alive, jax.random.uniform(key, (total,)), 2.0))

            def step(j, c):
                actor, opt_state, loss_sum, count = c
                at = j * batch + jnp.arange(batch)
                weight = (at < n_alive).astype(jnp.float32)
                idx = order[jnp.minimum(at, total - 1)]
                loss, g = grad(actor, obs[idx], label[idx], weight)
                updates, opt_state = opt.update(g, opt_state, actor)
                n = jnp.sum(weight)
                return optax.apply_updates(actor, updates), opt_state, loss_sum + loss * n, count + n

            actor, opt_state = carry
            n_batches = (n_alive + batch - 1) // batch
            actor, opt_state, loss_sum, count = jax.lax.fori_loop(
                0, n_batches, step, (actor, opt_state, jnp.float32(0.0), jnp.float32(0.0)))
            return (actor, opt_state), loss_sum / jnp.maximum(count, 1.0)

        keys = jax.random.split(jax.random.fold_in(state.key, state.iteration), distill.epochs)
        (actor, opt_state), losses = jax.lax.scan(epoch, (state.params.actor, state.opt_state), keys)
        metrics = {"bc/loss": losses[-1], "bc/loss_first_epoch": losses[0],
                   "bc/updates": distill.epochs * ((n_alive + batch - 1) // batch).astype(jnp.float32)}
        return state.replace(params=state.params.replace(actor=actor), opt_state=opt_state,
                             iteration=state.iteration + 1), metrics

    return Distiller(config=config, distill=distill, env=env, networks=networks, actor=actor,
                     init=jax.jit(init), rollout=jax.jit(rollout),
                     collect=jax.jit(collect, donate_argnums=0), fit=jax.jit(fit, donate_argnums=0))


def dataset_bytes(config: TrainConfig, distill: DistillConfig, obs_size: int) -> int:
    """Bytes of the ring buffer and of one iteration's recorded samples (before they are stored)."""
    samples = distill.episodes_per_iteration * config.env.episode_steps
    per_sample = 4 * (obs_size + 2) + 1
    return (distill.dataset_iterations + 1) * samples * per_sample + samples * 4 * (obs_size + 4)


def check_memory(config: TrainConfig, distill: DistillConfig, env: NavEnv) -> None:
    """A one-line `resources.TooLarge` when the dataset or an evaluation cannot fit the device."""
    resources.check_fits(dataset_bytes(config, distill, env.observation_size),
                         f"distill.episodes_per_iteration {distill.episodes_per_iteration} x "
                         f"env.episode_steps {config.env.episode_steps} x "
                         f"distill.dataset_iterations {distill.dataset_iterations}")
    evaluation.check_trials_fit(env, distill.eval_trials, f"distill.eval_trials {distill.eval_trials}")


# ------------------------------------------------------------------------------- the run


def _floats(tree: dict) -> dict:
    """Metrics as Python floats, NaN (no episode of that kind) as None."""
    out = {}
    for k, v in jax.device_get(tree).items():
        v = float(v)
        out[k] = v if math.isfinite(v) else None
    return out


def _pct(v) -> str:
    return "  -  " if v is None else f"{100 * v:5.1f}%"


def run(config: TrainConfig, distill: DistillConfig, run_dir: Path, preset_name: str,
        distiller: Distiller | None = None, log: Callable[[str], Any] | None = None) -> dict:
    """Distill into run_dir (config.json, meta.json, metrics.jsonl, policy.*, eval/,
    summary.json); returns the summary. FloatingPointError when the fit's loss goes non-finite."""
    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    distiller = distiller or make_distiller(config, distill)
    env, networks = distiller.env, distiller.networks
    ckpt.atomic_write_json(run_dir / "config.json", {
        "config": to_dict(config), "distill": to_dict(distill), "preset": preset_name,
        "command": "distill"})
    ckpt.atomic_write_json(run_dir / "meta.json", {
        "versions": ckpt.versions(), "device": ckpt.device_info(), "argv": sys.argv,
        "started": datetime.datetime.now().isoformat(timespec="seconds")})

    def evaluate(params):
        policy = Policy(networks, params, config.env, config.ppo, str(run_dir))
        results, _ = evaluation.evaluate(policy, (config.eval_scenario,), distill.eval_trials,
                                         distill.eval_seed, env=env)
        return policy, results

    log(f"distilling the privileged planner into the {config.ppo.lidar_encoder} "
        f"{'-'.join(map(str, config.ppo.hidden_sizes))} actor on {config.env.scenario} "
        f"({config.env.backend}): {distill.iterations} iterations x "
        f"{distill.episodes_per_iteration} episodes x {config.env.episode_steps} steps -> {run_dir}")
    state = distiller.init(jax.random.PRNGKey(distill.seed))
    started, samples, iteration_s = time.time(), 0, []
    with io_safe.open_append(run_dir / "metrics.jsonl") as metrics_file:
        for i in range(distill.iterations):
            t0 = time.time()
            state, stats = distiller.collect(state)
            state, fitted = distiller.fit(state)
            record = {"iteration": i + 1, **_floats(stats), **_floats(fitted)}
            iteration_s.append(time.time() - t0)
            if record["bc/loss"] is None:
                raise FloatingPointError(f"the behaviour-cloning loss went non-finite in iteration "
                                         f"{i + 1}; stopped, no policy written")
            samples += int(record["data/new_samples"])
            record.update(iteration_s=iteration_s[-1], samples_total=samples)
            line = (f"[{i + 1:3d}/{distill.iterations}] beta {record['beta']:.3f} | bc loss "
                    f"{record['bc/loss']:.4f} | student {int(record['student/episodes']):4d} eps: "
                    f"success {_pct(record['student/success'])} collision "
                    f"{_pct(record['student/collision'])} timeout {_pct(record['student/timeout'])}"
                    f" | {record['data/samples']:.0f} samples | {iteration_s[-1]:.1f} s")
            last = i + 1 == distill.iterations
            if distill.eval_every and (i + 1) % distill.eval_every == 0 and not last:
                result = evaluate(state.params)[1][config.eval_scenario]
                record.update({f"eval/{k}": v for k, v in result.items() if isinstance(v, (int, float))})
                line += (f" | held-out {config.eval_scenario}: success "
                         f"{_pct(result['success_rate'])} collision {_pct(result['collision_rate'])}")
            metrics_file.write(json.dumps(ckpt.jsonable(record)) + "\n")
            metrics_file.flush()
            log(line)

    train_s = time.time() - started
    ckpt.save_policy(run_dir, state.params, config,
                     {"env_steps": samples, "seed": distill.seed, "distill": to_dict(distill),
                      "trained_by": "distill: DAgger from the privileged planner (mjxnav.runs.distill)"})
    policy, results = evaluate(state.params)
    final = results[config.eval_scenario]
    evaluation.write_results(run_dir / "eval", results, policy, distill.eval_trials,
                             distill.eval_seed, True)
    with io_safe.open_append(run_dir / "metrics.jsonl") as f:
        f.write(json.dumps(ckpt.jsonable({"iteration": distill.iterations, "final_eval": True,
                                          **{f"eval/{k}": v for k, v in final.items()
                                             if isinstance(v, (int, float))}})) + "\n")
    summary = {"iterations": distill.iterations, "samples": samples, "train_wall_s": train_s,
               "first_iteration_s": iteration_s[0],
               "steady_iteration_s": (float(np.mean(iteration_s[1:])) if len(iteration_s) > 1
                                      else None),
               "compilations": {"collect": distiller.collect._cache_size(),
                                "fit": distiller.fit._cache_size()},
               "eval": {"scenario": config.eval_scenario, "trials": distill.eval_trials, **final}}
    ckpt.atomic_write_json(run_dir / "summary.json", ckpt.jsonable(summary))
    log(f"final evaluation, {config.eval_scenario}, {distill.eval_trials} held-out trials: success "
        f"{100 * final['success_rate']:.1f} %, collision {100 * final['collision_rate']:.1f} %, "
        f"timeout {100 * final['timeout_rate']:.1f} %")
    log(f"policy: {run_dir / ckpt.POLICY_JSON}")
    return summary

