"""N members trained at once in one vmapped program (`python -m mjxnav.sweep`, see
`mjxnav.cli.sweep` for the command and the folder it writes): the members, their configs and
hyperparameters, the vmapped state, and `run_sweep`."""

from __future__ import annotations

import dataclasses
import itertools
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mjxnav import evaluation
from mjxnav.config import (
    ConfigError,
    TrainConfig,
    from_dict,
    load_config_json,
    override,
    to_dict,
)
from mjxnav.learn import checkpoint as ckpt
from mjxnav.learn import loop, ppo
from mjxnav.learn.networks import Params
from mjxnav.learn.ppo import HYPERPARAMS, Hyperparams, TrainState
from mjxnav.runs.rundir import load_resume_state
from mjxnav.task import autoreset, curriculum
from mjxnav.task.env import NavEnv
from mjxnav.task.rewards import WEIGHTS

BUDGET = "ppo.collision_budget"
"""A `--set` field kept in `TrainState.constraint` (`mjxnav.learn.constraint`), not in the
hyperparameters: every member of a sweep that sets it runs with a budget, 1 never binding."""
SWEEPABLE = (tuple(f"ppo.{k}" for k in HYPERPARAMS) + tuple(f"env.reward.{k}" for k in WEIGHTS)
             + ("env.curriculum.replay_prob", BUDGET))
"""Fields `--set` accepts."""
TRAIN_CURVES = ("episode/success", "episode/collision", "episode/timeout", "episode/reached",
                "episode/return", "episode/count", "ppo/policy_std", "ppo/approx_kl",
                "ppo/explained_variance", "ppo/value_loss", "ppo/entropy",
                "episode/lidar_utilization")
"""Training figures recorded per chunk and member (`loop.chunk_means`: the `episode/*`
figures per episode that ended in the chunk, the rest per iteration)."""


@dataclasses.dataclass(frozen=True)
class Member:
    """One trained configuration of a sweep."""

    seed: int
    settings: tuple[tuple[str, float], ...] = ()
    """(field, value) pairs from `--set`, e.g. (("ppo.learning_rate", 1e-3),)."""

    @property
    def setting_name(self) -> str:
        """The settings without the seed: the group a seed belongs to ("base" if none)."""
        return ",".join(f"{f.split('.')[-1]}={v:g}" for f, v in self.settings) or "base"

    @property
    def name(self) -> str:
        """A folder-safe name, e.g. `learning_rate=0.001-seed2`."""
        prefix = "-".join(f"{f.split('.')[-1]}={v:g}" for f, v in self.settings)
        return f"{prefix}-seed{self.seed}" if prefix else f"seed{self.seed}"


def make_members(seeds, sets: dict[str, list[float]]) -> list[Member]:
    """The grid of seeds and every set's values, seeds varying fastest."""
    fields = list(sets)
    members = []
    for values in itertools.product(*(sets[f] for f in fields)):
        settings = tuple(zip(fields, values))
        members.extend(Member(seed, settings) for seed in seeds)
    return members


def grid_of(members) -> dict:
    """{"seeds": [...], "sets": [[field, [values]], ...]}, in `--set` order: what `make_members`
    rebuilds a grid's members from (`--resume` does)."""
    seeds = list(dict.fromkeys(m.seed for m in members))
    fields = [f for f, _ in members[0].settings] if members else []
    return {"seeds": seeds,
            "sets": [[f, list(dict.fromkeys(dict(m.settings)[f] for m in members))] for f in fields]}


def member_config(config: TrainConfig, member: Member) -> TrainConfig:
    """The plain TrainConfig that trains what `member` trains (validated): for the record, and
    for the saved policy's files."""
    return dataclasses.replace(override(config, dict(member.settings)), seed=member.seed)


def member_hyper(config: TrainConfig, members) -> tuple[Hyperparams, dict[str, jax.Array]]:
    """Stacked Hyperparams (M,) and reward weights (M,) of the members; the weights' dict also
    holds "replay_prob" (M,), each member's `env.curriculum.replay_prob`, and "collision_budget"
    (M,), its `ppo.collision_budget`."""
    per_member = [member_config(config, m) for m in members]
    hyper = jax.tree.map(lambda *xs: jnp.stack(xs),
                         *[Hyperparams.create(c.ppo) for c in per_member])
    weights = {k: jnp.asarray([getattr(c.env.reward, k) for c in per_member], jnp.float32)
               for k in WEIGHTS}
    weights["replay_prob"] = jnp.asarray([c.env.curriculum.replay_prob for c in per_member],
                                         jnp.float32)
    weights["collision_budget"] = jnp.asarray([c.ppo.collision_budget for c in per_member],
                                              jnp.float32)
    return hyper, weights


def sweep_env_config(config: TrainConfig, members):
    """The EnvConfig every member's environments are built from: the base one, with the
    curriculum on if any member's is (the largest `replay_prob`; each member's own goes into
    its environments' state, so a member at 0 draws every layout fresh, as with it off)."""
    probs = [member_config(config, m).env.curriculum.replay_prob for m in members]
    curriculum = dataclasses.replace(config.env.curriculum, replay_prob=max(probs, default=0.0))
    return dataclasses.replace(config.env, curriculum=curriculum)


@struct.dataclass
class SweepState:
    """The arrays a sweep carries from chunk to chunk, as its checkpoints hold them (the curves
    and the bookkeeping go into the checkpoint's metadata)."""

    train: TrainState
    """Every member's training state, every leaf (M, ...)."""
    good: Params
    """Every member's last finite parameters, every leaf (M, ...): `train.params` but for a
    member that went non-finite."""

    @property
    def iteration(self) -> jax.Array:
        """() PPO iterations done, the same for every member."""
        return self.train.iteration[0]

    @property
    def env_steps(self) -> jax.Array:
        """() environment steps of one member."""
        return self.train.env_steps[0]


@dataclasses.dataclass
class SweepResult:
    members: list[Member]
    params: object
    """Final parameters, every leaf (M, ...) (a member that went non-finite: its last finite)."""
    curves: dict
    finals: list[dict] | None
    """Per member, `mjxnav.evaluate.summarize`'s dict of the final evaluation (None without)."""
    nan_members: list[str]
    timing: dict
    networks: object = None
    """The members' `mjxnav.learn.networks.Networks` (one architecture for all)."""
    stopped: bool = False
    """Whether `stop` ended the sweep before its last chunk (then `finals` is None)."""


def run_sweep(config: TrainConfig, members, log=print, evaluate_every: int | None = None,
              final_eval: bool = True, out: Path | None = None, resume: bool = False,
              stop: Callable[[loop.Chunk], bool] | None = None) -> SweepResult:
    """Train every member of the sweep in one vmapped program and evaluate them (module doc).

    `evaluate_every` (chunks; default `config.eval_every_chunks`, 0 for never) sets the periodic
    held-out evaluations; `final_eval=False` skips the one at the end too (callers that
    evaluate on scenarios of their own, as `experiments/`), leaving `finals` None. `log` gets
    progress lines (None for silence).

    With `out`, the sweep keeps itself there as it goes: a checkpoint every
    `config.checkpoint_every_chunks` chunks and at the end, curves.json after every evaluation
    and checkpoint (the module docstring). `resume=True` continues from the newest checkpoint
    in `out` that loads (or from the start if there is none yet) to the numbers of a sweep that
    never stopped. `stop(chunk)` is asked after every chunk but the last: True ends the sweep
    there, checkpointed (with `out`), and the result says `stopped`."""

    if resume and out is None:
        raise ValueError("run_sweep: resume=True needs the folder `out` to resume from")
    env = NavEnv(sweep_env_config(config, members))
    budgets = [member_config(config, m).ppo.collision_budget for m in members]
    if any(b < 0 for b in budgets) and any(b >= 0 for b in budgets):
        raise ConfigError(f"{BUDGET} must be in [0, 1] for every member of a sweep that sets it "
                          f"(1 never binds: the run without a budget; got {budgets})")
    if budgets and budgets[0] >= 0 and config.ppo.collision_budget < 0:
        config = dataclasses.replace(config, ppo=dataclasses.replace(
            config.ppo, collision_budget=budgets[0]))
    trainer = ppo.make_train(config, env)
    hyper, weights = member_hyper(config, members)
    keys = jnp.stack([jax.random.PRNGKey(m.seed) for m in members])

    def init(keys, hyper, weights):
        state = jax.vmap(trainer.init)(keys, hyper)
        info = dict(state.env_state.info)
        # Each member's reward weights, in every one of its environments.
        nav = info["nav"]
        nav = nav.replace(reward_weights={
            k: jnp.broadcast_to(weights[k][:, None], v.shape) for k, v in nav.reward_weights.items()})
        if env.curriculum.enabled:  # and each member's replay probability
            levels = nav.curriculum
            nav = nav.replace(curriculum=levels.replace(replay_prob=jnp.broadcast_to(
                weights["replay_prob"][:, None], levels.replay_prob.shape)))
        info["nav"] = nav
        state = state.replace(env_state=state.env_state.replace(info=info))
        if state.constraint is not None:
            state = state.replace(constraint=state.constraint.replace(
                budget=weights["collision_budget"]))
        return state

    def init_sweep(keys, hyper, weights) -> SweepState:
        state = init(keys, hyper, weights)
        return SweepState(train=state, good=state.params)

    chunk_fn = jax.jit(jax.vmap(trainer.chunk), donate_argnums=0)
    every = config.eval_every_chunks if evaluate_every is None else evaluate_every
    eval_layouts = evaluation.scenario_layouts(config.eval_scenario, config.eval_trials, config.eval_seed,
                                             env.config.arena)

    def evaluate_all(params) -> list[dict]:
        out = []
        for i in range(len(members)):
            policy = ckpt.Policy(trainer.networks, jax.tree.map(lambda x: x[i], params),
                                 config.env, config.ppo, "sweep member")
            rollout = evaluation.run_trials(policy, env, eval_layouts, config.eval_seed)
            summary = evaluation.summarize(rollout.outcome)
            summary["episode_length_s"] *= config.env.control_period_s
            out.append(summary)
        return out

    names = [m.name for m in members]
    nan_members: set[str] = set()
    # With the curriculum, a collision budget or layout_draw "rollout" on, their figures are
    # curves too.
    train_curves = (TRAIN_CURVES + (curriculum.METRICS if env.curriculum.enabled else ())
                    + (("constraint/multiplier",) if config.ppo.collision_budget >= 0 else ())
                    + ((autoreset.REUSED_METRIC,) if env.draw.refreshes else ()))
    curves = {"env_steps": [], "wall_s": [], "train": {k: [] for k in train_curves},
              "eval": {"env_steps": [], "success": [], "collision": [], "timeout": [], "wall_s": []}}
    chunk_steps = trainer.steps_per_iteration * config.iterations_per_chunk
    finals = None
    # The time of the earlier segments of a resumed sweep (in every checkpoint).
    prior = {"compile_s": 0.0, "train_s": 0.0, "eval_s": 0.0, "steady_s": 0.0, "steady_chunks": 0,
             "segments": 0}
    first_chunk = 0
    clock = loop.Clock()
    if resume and ckpt.list_checkpoints(out):
        template = jax.eval_shape(init_sweep, keys, hyper, weights)
        saved, meta, path = load_resume_state(out, template, to_dict(config))
        if meta.get("sweep_members") != names:
            raise ckpt.CheckpointError(f"--resume: {path} was written by a sweep of other members")
        state, good = saved.train, jax.device_get(saved.good)
        curves, finals, nan_members = meta["curves"], meta["finals"], set(meta["nan_members"])
        prior.update(meta["timing"])
        first_chunk = meta["iteration"] // config.iterations_per_chunk
        log and log(f"resuming {out} from {path.name}: {first_chunk} of {trainer.num_chunks} chunks done")
    else:
        if resume:
            log and log(f"{out} has no checkpoint yet: starting from the first chunk")
        state = jax.jit(init)(keys, hyper, weights)
        good = jax.device_get(state.params)

    def timing() -> dict:
        """The sweep's time so far, over every segment."""
        return {"compile_s": prior["compile_s"] + (clock.compile_s or 0.0),
                "train_s": prior["train_s"] + clock.train_s(), "eval_s": prior["eval_s"] + clock.eval_s,
                "steady_s": prior["steady_s"] + clock.steady_s,
                "steady_chunks": prior["steady_chunks"] + clock.steady_chunks,
                "segments": prior["segments"] + 1}

    def keep_finite(chunk: loop.Chunk) -> None:
        """A member whose loss or parameters went non-finite keeps its last finite parameters."""
        nonlocal good
        bad = np.asarray(chunk.metrics["nan"]).max(axis=1) > 0
        nan_members.update(m.name for m, b in zip(members, bad) if b)
        params_now = jax.device_get(chunk.state.params)
        good = jax.tree.map(lambda new, old: np.where(bad.reshape((-1,) + (1,) * (old.ndim - 1)), old, new),
                            params_now, good)

    def record(chunk: loop.Chunk, clock: loop.Clock) -> None:
        """The chunk's training figures and evaluation in the curves, and a progress line."""
        nonlocal finals
        steps = (chunk.index + 1) * chunk_steps
        curves["env_steps"].append(steps)
        curves["wall_s"].append(prior["train_s"] + chunk.train_s)
        means = loop.chunk_means({k: chunk.metrics[k] for k in train_curves}, axis=1)
        for k in train_curves:
            curves["train"][k].append(np.asarray(means[k]).tolist())
        summaries = chunk.evaluation
        if summaries is not None:
            ev = curves["eval"]
            ev["env_steps"].append(steps)
            ev["wall_s"].append(prior["train_s"] + clock.train_s())
            for rate in ("success", "collision", "timeout"):
                ev[rate].append([s[f"{rate}_rate"] for s in summaries])
            if chunk.last:
                finals = summaries
            best = max(range(len(members)), key=lambda i: summaries[i]["success_rate"])
            log and log(f"{steps / 1e6:.1f}M steps per member: held-out success "
                + " ".join(f"{100 * s['success_rate']:.0f}" for s in summaries)
                + f" % (best {members[best].name})")
            if out is not None:
                write_curves(out, names, curves)
        elif log and (chunk.index % 10 == 0):
            log(f"{steps / 1e6:.1f}M steps per member, train success "
                + " ".join(f"{100 * v:.0f}" for v in curves["train"]["episode/success"][-1]) + " %")

    def save(chunk: loop.Chunk, clock: loop.Clock) -> None:
        """An atomic checkpoint of the whole sweep, then the curves."""
        ckpt.save_checkpoint(out, SweepState(train=chunk.state, good=good), {
            "config": to_dict(config), "sweep_members": names, "curves": curves,
            "finals": ckpt.jsonable(finals), "nan_members": sorted(nan_members), "timing": timing()})
        write_curves(out, names, curves)

    schedule = loop.Schedule(num_chunks=trainer.num_chunks, first_chunk=first_chunk, eval_every=every,
                             final_eval=final_eval,
                             checkpoint_every=config.checkpoint_every_chunks if out is not None else 0)
    hooks = loop.Hooks(check=keep_finite, evaluate=lambda chunk: evaluate_all(good), log=record,
                       checkpoint=save if out is not None else None, stop=stop)
    state, clock = loop.run_chunks(chunk_fn, state, schedule, hooks, clock)
    total = timing()
    timing_out = {
        "compile_s": total["compile_s"], "train_s": total["train_s"], "eval_s": total["eval_s"],
        "env_steps_per_member": trainer.num_chunks * chunk_steps,
        "steps_per_s_all_members": (total["steady_chunks"] * chunk_steps * len(members) / total["steady_s"]
                                    if total["steady_s"] > 0 else None),
        "compilations_of_chunk": chunk_fn._cache_size(),
        "segments": total["segments"],
    }
    return SweepResult(members=list(members), params=good, curves=curves, finals=finals,
                       nan_members=sorted(nan_members), timing=timing_out,
                       networks=trainer.networks,
                       stopped=len(curves["env_steps"]) < trainer.num_chunks)


def load_sweep(folder: Path) -> tuple[TrainConfig, list[Member], list[str]]:
    """(config, members, command line) of the stopped sweep in `folder`, from its config.json;
    a one-line ConfigError for a folder that is missing, finished or not a sweep's."""
    if not folder.is_dir():
        raise ConfigError(f"--resume: {folder} is not a folder")
    if (folder / "results.json").exists():
        raise ConfigError(f"--resume: {folder} holds a finished sweep (results.json): nothing to resume")
    path = folder / "config.json"
    if not path.is_file():
        raise ConfigError(f"--resume: {folder} is not a sweep's folder (no config.json)")
    saved = load_config_json(path, "--resume:")
    if not isinstance(saved, dict) or "grid" not in saved:
        hint = "; a training run resumes with python -m mjxnav.train --resume" if (
            isinstance(saved, dict) and "preset" in saved) else ""
        raise ConfigError(f"--resume: {folder} is not a sweep's folder (its config.json has no members{hint})")
    try:
        config = from_dict(TrainConfig, saved["config"], "config")
        members = make_members(saved["grid"]["seeds"], dict(saved["grid"]["sets"]))
        names = [m["name"] for m in saved["members"]]
        argv = list(saved["argv"])
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise ConfigError(f"--resume: {path} is damaged ({type(e).__name__}: {str(e)[:120]})") from None
    if [m.name for m in members] != names:
        raise ConfigError(f"--resume: {path} is damaged (its grid does not give its members)")
    return config, members, argv


def write_curves(out: Path, names: list[str], curves: dict) -> Path:
    """out/curves.json (atomically): the members' names and the curves."""
    ckpt.atomic_write_json(out / "curves.json", ckpt.jsonable({"members": list(names), **curves}))
    return out / "curves.json"
