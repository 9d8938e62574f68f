"""`python -m mjxnav.sweep`: train N members at once, one vmapped program, and compare them.

    python -m mjxnav.sweep --preset gpu --seeds 0,1,2 --ppo.num-envs 4096
    python -m mjxnav.sweep --preset cpu --seeds 0,1 --set ppo.learning_rate=3e-4,1e-3 \\
        --set env.reward.k_obs=-5,-10 --out runs/lr-sweep
    python -m mjxnav.sweep --resume runs/lr-sweep      # continue a stopped sweep exactly

Members are the grid of `--seeds` and every `--set FIELD=V1,V2,...`: here 2 seeds x 2 rates x 2
collision weights = 8 members. A member starts from `jax.random.PRNGKey(seed)`, as
`python -m mjxnav.train --seed SEED` does, so a one-member sweep of seed s with no `--set` trains
what that command trains (the same config, the same keys, the same numbers up to the order of
floating-point sums). `--set` takes the fields a run keeps as arrays: the PPO settings of
`mjxnav.ppo.HYPERPARAMS` (ppo.learning_rate, ppo.entropy_coef, ppo.clip_epsilon,
ppo.gae_lambda, ppo.gamma, ppo.value_coef) and the reward fields `mjxnav.rewards.WEIGHTS`
(env.reward.k_dis, ..., env.reward.k_clear, and the thresholds env.reward.speed_max_mps,
env.reward.clear_margin_m and env.reward.clear_lookahead_s). Anything structural (network widths, env counts,
the arena, the critic's inputs) is one config for every member: set it with
`--section.field value` as for `mjxnav.train`, and run another sweep to compare it.

Every member has `ppo.num_envs` environments of its own; all members step in one
`jax.vmap(Trainer.chunk)`, compiled once, driven by the host loop of `mjxnav.train`
(`mjxnav.loop.run_chunks`). Between chunks the host logs, and every
`eval_every_chunks` chunks (and at the end) evaluates each member's policy mean on
`eval_trials` held-out layouts of `eval_scenario` (the `eval_seed` stream, disjoint from
training). The folder `--out` receives:

- `config.json` (at the start): the base config, the members and the grid of seeds and values
  they come from, versions, device, command line;
- `checkpoints/ckpt_<iteration>.npz`, every `checkpoint_every_chunks` chunks and at the end (the
  newest two kept): the whole vmapped state (`SweepState`: every member's parameters, Adam
  state, environments and keys, and its last finite parameters), and in its metadata the
  curves so far, the non-finite members and the time so far, written atomically
  (`mjxnav.checkpoint`);
- `curves.json`: per chunk and member the training figures, and the periodic evaluations;
  rewritten (atomically) after every evaluation and checkpoint, so a killed sweep leaves them;
- `curves.png`: held-out success (and collision) against env steps, one line per member,
  colored by setting;
- `results.json`, `results.md`: per member the final evaluation (rates with 95 % Wilson
  intervals), per setting the mean over seeds, each seed's rate and the pooled interval;
- `members/<name>/policy.{npz,json}`: each member's final policy (`mjxnav.evaluate --policy`).

`curves.png`, `results.*` and `members/` are written at the end. `--resume DIR` (and nothing else: the config and the
members are DIR/config.json's) continues a stopped sweep from its newest checkpoint that loads,
falling back past damaged ones as `mjxnav.train --resume` does (from the start if it has none
yet), and appends to its curves: the parameters, curves and results are bit for bit those of a
sweep that never stopped (on the same machine; the times differ). SIGTERM (what `timeout`
sends) lets the running chunk finish, checkpoints it and exits with status 143; a second
SIGTERM ends the process at once, leaving the last periodic checkpoint.

A member whose loss or parameters go non-finite keeps its last finite parameters and is
reported; the others go on. Bad input prints one line and exits with status 2: among it an
`--out` that already holds a sweep, and a `--resume` of a finished sweep (results.json), of a
folder that is not a sweep's or whose checkpoints are all damaged.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import itertools
import json
import math
import signal
import sys
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mjxnav import checkpoint as ckpt
from mjxnav import loop
from mjxnav.config import ConfigError, TrainConfig, from_dict, override, preset, to_dict, validate
from mjxnav.networks import Params
from mjxnav.ppo import HYPERPARAMS, Hyperparams, TrainState
from mjxnav.rewards import WEIGHTS
from mjxnav.train import UsageError, load_resume_state

EXIT_USAGE = 2
EXIT_STOPPED = 128 + signal.SIGTERM
"""Status of a sweep that SIGTERM stopped at a chunk boundary (what a shell reports for a
process SIGTERM ended)."""
SWEEPABLE = tuple(f"ppo.{k}" for k in HYPERPARAMS) + tuple(f"env.reward.{k}" for k in WEIGHTS)
"""Fields `--set` accepts."""
TRAIN_CURVES = ("episode/success", "episode/collision", "episode/timeout", "episode/reached",
                "episode/return", "episode/count", "ppo/policy_std", "ppo/approx_kl",
                "ppo/explained_variance", "ppo/value_loss", "ppo/entropy",
                "episode/lidar_utilization")
"""Training figures recorded per chunk and member (means over the chunk's iterations)."""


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


def parse_set(text: str) -> tuple[str, list[float]]:
    """"ppo.learning_rate=3e-4,1e-3" -> ("ppo.learning_rate", [3e-4, 1e-3]); ConfigError else."""
    field, sep, values = text.partition("=")
    field = field.strip().replace("-", "_")
    if not sep or field not in SWEEPABLE:
        raise ConfigError(f"--set must be FIELD=V1,V2,... with FIELD one of {', '.join(SWEEPABLE)} "
                          f"(got {text!r})")
    try:
        numbers = [float(v) for v in values.split(",") if v.strip()]
    except ValueError:
        numbers = []
    if not numbers or not all(math.isfinite(v) for v in numbers) or len(set(numbers)) != len(numbers):
        raise ConfigError(f"--set {field} needs distinct finite numbers (got {values!r})")
    return field, numbers


def parse_seeds(text: str) -> list[int]:
    """"0,1,2" -> [0, 1, 2]; ConfigError on anything but distinct integers in [0, 2**31)."""
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        seeds = []
    if not seeds or len(set(seeds)) != len(seeds) or not all(0 <= s < 2**31 for s in seeds):
        raise ConfigError(f"--seeds must list distinct integers in [0, 2**31) (got {text!r})")
    return seeds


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
    return validate(dataclasses.replace(override(config, dict(member.settings)), seed=member.seed))


def member_hyper(config: TrainConfig, members) -> tuple[Hyperparams, dict[str, jax.Array]]:
    """Stacked Hyperparams (M,) and reward weights (M,) of the members."""
    per_member = [member_config(config, m) for m in members]
    hyper = jax.tree.map(lambda *xs: jnp.stack(xs),
                         *[Hyperparams.create(c.ppo) for c in per_member])
    weights = {k: jnp.asarray([getattr(c.env.reward, k) for c in per_member], jnp.float32)
               for k in WEIGHTS}
    return hyper, weights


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
    """The members' `mjxnav.networks.Networks` (one architecture for all)."""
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
    from mjxnav import evaluate, ppo
    from mjxnav.env import NavEnv

    if resume and out is None:
        raise ValueError("run_sweep: resume=True needs the folder `out` to resume from")
    env = NavEnv(config.env)
    trainer = ppo.make_train(config, env)
    hyper, weights = member_hyper(config, members)
    keys = jnp.stack([jax.random.PRNGKey(m.seed) for m in members])

    def init(keys, hyper, weights):
        state = jax.vmap(trainer.init)(keys, hyper)
        info = dict(state.env_state.info)
        # Each member's reward weights, in every one of its environments.
        info["reward_weights"] = {k: jnp.broadcast_to(weights[k][:, None], v.shape)
                                  for k, v in info["reward_weights"].items()}
        return state.replace(env_state=state.env_state.replace(info=info))

    def init_sweep(keys, hyper, weights) -> SweepState:
        state = init(keys, hyper, weights)
        return SweepState(train=state, good=state.params)

    chunk_fn = jax.jit(jax.vmap(trainer.chunk), donate_argnums=0)
    every = config.eval_every_chunks if evaluate_every is None else evaluate_every
    eval_layouts = evaluate.scenario_layouts(config.eval_scenario, config.eval_trials, config.eval_seed,
                                             env.config.arena)

    def evaluate_all(params) -> list[dict]:
        out = []
        for i in range(len(members)):
            policy = ckpt.Policy(trainer.networks, jax.tree.map(lambda x: x[i], params),
                                 config.env, config.ppo, "sweep member")
            rollout = evaluate.run_trials(policy, env, eval_layouts, config.eval_seed)
            summary = evaluate.summarize(rollout.outcome)
            summary["episode_length_s"] *= config.env.control_period_s
            out.append(summary)
        return out

    names = [m.name for m in members]
    nan_members: set[str] = set()
    curves = {"env_steps": [], "wall_s": [], "train": {k: [] for k in TRAIN_CURVES},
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
        for k in TRAIN_CURVES:
            curves["train"][k].append(np.asarray(chunk.metrics[k]).mean(axis=1).tolist())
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


# ------------------------------------------------------------------------------ reporting


def aggregate(members, finals) -> dict:
    """Per setting: mean rate over its seeds, each seed's rate, the pooled 95 % Wilson interval."""
    from mjxnav.evaluate import wilson_interval

    groups: dict[str, list[int]] = {}
    for i, m in enumerate(members):
        groups.setdefault(m.setting_name, []).append(i)
    out = {}
    for name, idx in groups.items():
        n = finals[idx[0]]["trials"]
        entry = {"seeds": [members[i].seed for i in idx], "trials_per_seed": n}
        for rate in ("success", "collision", "timeout", "reached"):
            values = [finals[i][f"{rate}_rate"] for i in idx]
            k = int(round(sum(v * n for v in values)))
            entry[f"{rate}_rate"] = float(np.mean(values))
            entry[f"{rate}_rate_seeds"] = values
            entry[f"{rate}_ci95"] = list(wilson_interval(k, n * len(idx)))
        out[name] = entry
    return out


def markdown(result: SweepResult, groups: dict, config: TrainConfig) -> str:
    pct = lambda r: f"{100 * r:.0f} %"  # noqa: E731
    ci = lambda c: f"[{100 * c[0]:.0f}, {100 * c[1]:.0f}]"  # noqa: E731
    lines = [f"Held-out evaluation: {config.eval_trials} `{config.eval_scenario}` layouts per member "
             f"(seed {config.eval_seed}), policy mean, after "
             f"{result.timing['env_steps_per_member']:,} env steps per member.", "",
             "| setting | seeds | success (mean) | per seed | pooled 95 % CI | collision | timeout |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for name, g in groups.items():
        lines.append(f"| {name} | {','.join(map(str, g['seeds']))} | {pct(g['success_rate'])} | "
                     f"{' / '.join(f'{100 * v:.0f}' for v in g['success_rate_seeds'])} | "
                     f"{ci(g['success_ci95'])} | {pct(g['collision_rate'])} | {pct(g['timeout_rate'])} |")
    lines += ["", "| member | success [95 % CI] | collision | timeout | reached |", "| --- | --- | --- | --- | --- |"]
    for m, s in zip(result.members, result.finals):
        lines.append(f"| {m.name} | {pct(s['success_rate'])} {ci(s['success_ci95'])} | "
                     f"{pct(s['collision_rate'])} | {pct(s['timeout_rate'])} | {pct(s['reached_rate'])} |")
    t = result.timing
    rate = t["steps_per_s_all_members"]
    speed = f" ({rate / 1e6:.2f} M env steps/s over all members)" if rate else ""
    segments = t["segments"]
    where = f" in the last of {segments} segments (a resumed sweep)" if segments > 1 else ""
    lines += ["", f"Compile {t['compile_s']:.1f} s, training {t['train_s']:.1f} s{speed}, "
              f"evaluations {t['eval_s']:.1f} s; the chunk compiled {t['compilations_of_chunk']} "
              f"time(s){where}."]
    if result.nan_members:
        lines.append(f"Non-finite loss or parameters (kept their last finite policy): "
                     f"{', '.join(result.nan_members)}.")
    return "\n".join(lines)


def curves_figure(result: SweepResult, path: Path) -> Path:
    from mjxnav import plots

    fig = plots.new_figure(11.0, 4.2)
    ax_s, ax_c = fig.subplots(1, 2)
    names = sorted({m.setting_name for m in result.members})
    colors = {n: f"C{i % 10}" for i, n in enumerate(names)}
    ev = result.curves["eval"]
    steps = np.asarray(ev["env_steps"]) / 1e6
    for key, ax in (("success", ax_s), ("collision", ax_c)):
        values = np.asarray(ev[key]) * 100  # (E, M)
        seen = set()
        for i, m in enumerate(result.members):
            label = m.setting_name if m.setting_name not in seen else None
            seen.add(m.setting_name)
            ax.plot(steps, values[:, i], "-o", ms=3, color=colors[m.setting_name], alpha=0.8, label=label)
        ax.set_xlabel("env steps per member (M)")
        ax.set_ylabel(f"held-out {key} (%)")
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
    ax_s.legend(fontsize=7)
    fig.suptitle("sweep: one line per member, colored by setting", fontsize=9)
    return plots.save(fig, path)


def sweep_record(config: TrainConfig, members, argv) -> dict:
    """config.json's content: the base config, the members and their grid, versions, device,
    command line."""
    return {
        "config": to_dict(config),
        "members": [{"name": m.name, "seed": m.seed, "settings": dict(m.settings)} for m in members],
        "grid": grid_of(members),
        "versions": ckpt.versions(), "device": ckpt.device_info(), "argv": list(argv),
    }


def write_curves(out: Path, names: list[str], curves: dict) -> Path:
    """out/curves.json (atomically): the members' names and the curves."""
    ckpt.atomic_write_json(out / "curves.json", ckpt.jsonable({"members": list(names), **curves}))
    return out / "curves.json"


def write_outputs(out: Path, config: TrainConfig, result: SweepResult, argv) -> list[Path]:
    groups = aggregate(result.members, result.finals)
    record = {**sweep_record(config, result.members, argv),
              "finished": datetime.datetime.now().isoformat(timespec="seconds")}
    ckpt.atomic_write_json(out / "config.json", record)
    write_curves(out, [m.name for m in result.members], result.curves)
    results = {"eval": {"scenario": config.eval_scenario, "trials": config.eval_trials,
                        "seed": config.eval_seed},
               "settings": groups,
               "members": {m.name: s for m, s in zip(result.members, result.finals)},
               "nan_members": result.nan_members, "timing": result.timing,
               "device": ckpt.device_info()}
    ckpt.atomic_write_json(out / "results.json", ckpt.jsonable(results))
    ckpt.atomic_write(out / "results.md", (markdown(result, groups, config) + "\n").encode())
    paths = [out / "config.json", out / "curves.json", out / "results.json", out / "results.md",
             curves_figure(result, out / "curves.png")]
    for i, m in enumerate(result.members):
        params = jax.tree.map(lambda x: np.asarray(x[i]), result.params)
        ckpt.save_policy(out / "members" / m.name, params, member_config(config, m),
                         {"seed": m.seed, "env_steps": result.timing["env_steps_per_member"],
                          "sweep_member": m.name})
    return paths


# ------------------------------------------------------------------------------ command line


def parse_args(argv):
    from mjxnav.train import default_preset, parse_config_options

    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--preset", default=None)
    pre.add_argument("--seeds", default="0")
    pre.add_argument("--set", action="append", default=[], dest="sets")
    pre.add_argument("--out", default=None)
    known, rest = pre.parse_known_args(argv)
    if any(a in ("-h", "--help") for a in rest):
        print(__doc__)
        print("options: --preset NAME  --seeds LIST  --set FIELD=V1,V2  --out DIR  "
              "and any --section.field of mjxnav.train\n")
    name = known.preset or default_preset()
    config = parse_config_options(preset(name), rest, prog="python -m mjxnav.sweep")
    config = validate(dataclasses.replace(config, progress=False))
    seeds = parse_seeds(known.seeds)
    sets: dict[str, list[float]] = {}
    for text in known.sets:
        field, values = parse_set(text)
        if field in sets:
            raise ConfigError(f"--set {field} given twice")
        sets[field] = values
    members = make_members(seeds, sets)
    for m in members:
        member_config(config, m)  # every member's values pass validation
    out = Path(known.out) if known.out else ckpt.run_dir_name(f"sweep-{name}")
    return config, members, out


def resume_folder(argv) -> Path | None:
    """DIR of `--resume DIR` (None without it); ConfigError if anything else is on the line."""
    for i, arg in enumerate(argv):
        if arg == "--resume" or arg.startswith("--resume="):
            inline = arg.startswith("--resume=")
            folder = arg.partition("=")[2] if inline else (argv[i + 1] if i + 1 < len(argv) else "")
            others = argv[:i] + argv[i + (1 if inline else 2):]
            if not folder or folder.startswith("--"):
                raise ConfigError("--resume needs the folder of a stopped sweep")
            if others:
                raise ConfigError("--resume takes the sweep's saved config and members: nothing else "
                                  f"may be given (got {' '.join(others)})")
            return Path(folder)
    return None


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
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ConfigError(f"--resume: {path} is damaged and cannot be read ({type(e).__name__}: "
                          f"{str(e)[:120]})") from None
    if not isinstance(saved, dict) or "grid" not in saved:
        hint = "; a training run resumes with python -m mjxnav.train --resume" if (
            isinstance(saved, dict) and "preset" in saved) else ""
        raise ConfigError(f"--resume: {folder} is not a sweep's folder (its config.json has no members{hint})")
    try:
        config = validate(from_dict(TrainConfig, saved["config"]))
        members = make_members(saved["grid"]["seeds"], dict(saved["grid"]["sets"]))
        names = [m["name"] for m in saved["members"]]
        argv = list(saved["argv"])
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise ConfigError(f"--resume: {path} is damaged ({type(e).__name__}: {str(e)[:120]})") from None
    if [m.name for m in members] != names:
        raise ConfigError(f"--resume: {path} is damaged (its grid does not give its members)")
    return config, members, argv


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        folder = resume_folder(argv)
        if folder is None:
            config, members, out = parse_args(argv)
            if (out / "results.json").exists():
                raise ConfigError(f"--out {out} already holds a sweep's results; choose another folder")
            if (out / "config.json").exists():
                raise ConfigError(f"--out {out} already holds a sweep: continue it with --resume {out}, "
                                  "or choose another folder")
            command = ["python -m mjxnav.sweep", *argv]
        else:
            out = folder
            config, members, command = load_sweep(folder)
        try:
            ckpt.probe_writable(out / ckpt.CHECKPOINT_DIR)
        except OSError as e:
            raise ConfigError(f"--out {out} is not writable: {e.strerror or e}") from None
    except (ConfigError, UsageError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    log = lambda msg: print(f"[{datetime.datetime.now():%H:%M:%S}] {msg}", file=sys.stderr, flush=True)  # noqa: E731
    if folder is None:
        ckpt.atomic_write_json(out / "config.json", sweep_record(config, members, command))
    log(f"sweep of {len(members)} members x {config.ppo.num_envs} envs, {config.env.scenario} "
        f"({config.env.backend}), {config.ppo.total_timesteps:,} steps each -> {out}")
    try:
        with loop.StopOnSignal() as stop:
            result = run_sweep(config, members, log, out=out, resume=folder is not None, stop=stop)
    except (UsageError, ckpt.CheckpointError) as e:  # a resume whose checkpoints do not load
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as e:
        print(f"error: cannot write in {out}: {e.strerror or e}; the last checkpoint is kept", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"\ninterrupted; continue from the last checkpoint with python -m mjxnav.sweep --resume {out}",
              file=sys.stderr)
        return 130
    if result.stopped:
        print(f"stopped by SIGTERM after {result.curves['env_steps'][-1]:,} of "
              f"{result.timing['env_steps_per_member']:,} env steps per member, checkpointed; continue "
              f"with python -m mjxnav.sweep --resume {out}", file=sys.stderr)
        return EXIT_STOPPED
    write_outputs(out, config, result, command)
    print(markdown(result, aggregate(result.members, result.finals), config))
    return 0


if __name__ == "__main__":
    sys.exit(main())
