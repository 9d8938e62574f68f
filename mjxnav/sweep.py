"""`python -m mjxnav.sweep`: train N members at once, one vmapped program, and compare them.

    python -m mjxnav.sweep --preset gpu --seeds 0,1,2 --ppo.num-envs 4096
    python -m mjxnav.sweep --preset cpu --seeds 0,1 --set ppo.learning_rate=3e-4,1e-3 \\
        --set env.reward.k_obs=-5,-10 --out runs/lr-sweep

Members are the grid of `--seeds` and every `--set FIELD=V1,V2,...`: here 2 seeds x 2 rates x 2
collision weights = 8 members. A member starts from `jax.random.PRNGKey(seed)`, as
`python -m mjxnav.train --seed SEED` does, so a one-member sweep of seed s with no `--set` trains
what that command trains (the same config, the same keys, the same numbers up to the order of
floating-point sums). `--set` takes the fields a run keeps as arrays: the PPO settings of
`mjxnav.ppo.HYPERPARAMS` (ppo.learning_rate, ppo.entropy_coef, ppo.clip_epsilon,
ppo.gae_lambda, ppo.gamma, ppo.value_coef) and the reward weights `mjxnav.rewards.WEIGHTS`
(env.reward.k_dis, ..., env.reward.k_step). Anything structural (network widths, env counts,
the arena, the critic's inputs) is one config for every member: set it with
`--section.field value` as for `mjxnav.train`, and run another sweep to compare it.

Every member has `ppo.num_envs` environments of its own; all members step in one
`jax.vmap(Trainer.chunk)`, compiled once, driven by the host loop of `mjxnav.train`
(`mjxnav.loop.run_chunks`). Between chunks the host logs, and every
`eval_every_chunks` chunks (and at the end) evaluates each member's policy mean on
`eval_trials` held-out layouts of `eval_scenario` (the `eval_seed` stream, disjoint from
training). The folder `--out` receives:

- `config.json`: the base config, the members, versions, device, command line;
- `curves.json`: per chunk and member the training figures, and the periodic evaluations;
- `curves.png`: held-out success (and collision) against env steps, one line per member,
  colored by setting;
- `results.json`, `results.md`: per member the final evaluation (rates with 95 % Wilson
  intervals), per setting the mean over seeds, each seed's rate and the pooled interval;
- `members/<name>/policy.{npz,json}`: each member's final policy (`mjxnav.evaluate --policy`).

A member whose loss or parameters go non-finite keeps its last finite parameters and is
reported; the others go on. Bad input prints one line and exits with status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import itertools
import math
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mjxnav import checkpoint as ckpt
from mjxnav import loop
from mjxnav.config import ConfigError, TrainConfig, override, preset, to_dict, validate
from mjxnav.ppo import HYPERPARAMS, Hyperparams
from mjxnav.rewards import WEIGHTS

EXIT_USAGE = 2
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


def run_sweep(config: TrainConfig, members, log=print, evaluate_every: int | None = None,
              final_eval: bool = True) -> SweepResult:
    """Train every member of the sweep in one vmapped program and evaluate them (module doc).

    `evaluate_every` (chunks; default `config.eval_every_chunks`, 0 for never) sets the periodic
    held-out evaluations; `final_eval=False` skips the one at the end too (callers that
    evaluate on scenarios of their own, as `experiments/`), leaving `finals` None. `log` gets
    progress lines (None for silence)."""
    from mjxnav import evaluate, ppo
    from mjxnav.env import NavEnv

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

    clock = loop.Clock()
    state = jax.jit(init)(keys, hyper, weights)
    good = jax.device_get(state.params)
    nan_members: set[str] = set()
    curves = {"env_steps": [], "wall_s": [], "train": {k: [] for k in TRAIN_CURVES},
              "eval": {"env_steps": [], "success": [], "collision": [], "timeout": [], "wall_s": []}}
    chunk_steps = trainer.steps_per_iteration * config.iterations_per_chunk
    finals = None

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
        curves["wall_s"].append(chunk.train_s)
        for k in TRAIN_CURVES:
            curves["train"][k].append(np.asarray(chunk.metrics[k]).mean(axis=1).tolist())
        summaries = chunk.evaluation
        if summaries is not None:
            ev = curves["eval"]
            ev["env_steps"].append(steps)
            ev["wall_s"].append(clock.train_s())
            for rate in ("success", "collision", "timeout"):
                ev[rate].append([s[f"{rate}_rate"] for s in summaries])
            if chunk.last:
                finals = summaries
            best = max(range(len(members)), key=lambda i: summaries[i]["success_rate"])
            log and log(f"{steps / 1e6:.1f}M steps per member: held-out success "
                + " ".join(f"{100 * s['success_rate']:.0f}" for s in summaries)
                + f" % (best {members[best].name})")
        elif log and (chunk.index % 10 == 0):
            log(f"{steps / 1e6:.1f}M steps per member, train success "
                + " ".join(f"{100 * v:.0f}" for v in curves["train"]["episode/success"][-1]) + " %")

    schedule = loop.Schedule(num_chunks=trainer.num_chunks, eval_every=every, final_eval=final_eval)
    hooks = loop.Hooks(check=keep_finite, evaluate=lambda chunk: evaluate_all(good), log=record)
    state, clock = loop.run_chunks(chunk_fn, state, schedule, hooks, clock)
    member_steps = trainer.num_chunks * chunk_steps
    timing = {
        "compile_s": clock.compile_s, "train_s": clock.train_s(), "eval_s": clock.eval_s,
        "env_steps_per_member": member_steps,
        "steps_per_s_all_members": (clock.steady_chunks * chunk_steps * len(members) / clock.steady_s
                                    if clock.steady_s > 0 else None),
        "compilations_of_chunk": chunk_fn._cache_size(),
    }
    return SweepResult(members=list(members), params=good, curves=curves, finals=finals,
                       nan_members=sorted(nan_members), timing=timing,
                       networks=trainer.networks)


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
    lines += ["", f"Compile {t['compile_s']:.1f} s, training {t['train_s']:.1f} s{speed}, "
              f"evaluations {t['eval_s']:.1f} s; the chunk compiled {t['compilations_of_chunk']} time(s)."]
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


def write_outputs(out: Path, config: TrainConfig, result: SweepResult, argv) -> list[Path]:
    groups = aggregate(result.members, result.finals)
    record = {
        "config": to_dict(config),
        "members": [{"name": m.name, "seed": m.seed, "settings": dict(m.settings)} for m in result.members],
        "versions": ckpt.versions(), "device": ckpt.device_info(), "argv": list(argv),
        "finished": datetime.datetime.now().isoformat(timespec="seconds"),
    }
    ckpt.atomic_write_json(out / "config.json", record)
    ckpt.atomic_write_json(out / "curves.json", ckpt.jsonable({"members": [m.name for m in result.members],
                                                           **result.curves}))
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
    import tyro

    from mjxnav.train import default_preset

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
    config = tyro.cli(TrainConfig, default=preset(name), args=rest, prog="python -m mjxnav.sweep")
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


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        config, members, out = parse_args(argv)
        if (out / "results.json").exists():
            raise ConfigError(f"--out {out} already holds a sweep's results; choose another folder")
        try:
            out.mkdir(parents=True, exist_ok=True)
            (out / ".write_test").write_text("ok")
            (out / ".write_test").unlink()
        except OSError as e:
            raise ConfigError(f"--out {out} is not writable: {e.strerror or e}") from None
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    log = lambda msg: print(f"[{datetime.datetime.now():%H:%M:%S}] {msg}", file=sys.stderr, flush=True)  # noqa: E731
    log(f"sweep of {len(members)} members x {config.ppo.num_envs} envs, {config.env.scenario} "
        f"({config.env.backend}), {config.ppo.total_timesteps:,} steps each -> {out}")
    result = run_sweep(config, members, log)
    write_outputs(out, config, result, ["python -m mjxnav.sweep", *argv])
    print(markdown(result, aggregate(result.members, result.finals), config))
    return 0


if __name__ == "__main__":
    sys.exit(main())
