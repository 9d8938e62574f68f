"""What the paper's experiments share: budgets, seed sweeps, evaluation, aggregation, outputs.

Budgets (`BUDGETS`, each a frozen `Budget`; `train_config(budget, arena, seed)` builds the
exact `TrainConfig`, recorded whole in every result file):

| budget | preset | backend | envs per seed | unroll | minibatches x epochs | lr | steps per seed | eval trials |
| --- | --- | --- | --- | --- | --- | --- | --- | --- |
| tiny  | tiny | rigid | 16     | 16 | 2 x 2 | 1e-3 | 512   | 8 (100-step episodes, 32-32 MLP; tests and CI) |
| small | cpu  | rigid | 256    | 32 | 4 x 4 | 1e-3, linear decay | 4.0 M | 100 |
| full  | gpu  | mjx   | 4,096  | 32 | 8 x 4 | 3e-3, linear decay | 200 M | 100 |

Everything else comes from the preset (`mjxnav.config`): `cpu` and `gpu` use a learned log-std
starting at variance 0.25, GAE lambda 0.95, 800-step episodes and a linear learning-rate
decay; `cpu` 64-64 MLPs and the signed distance reward, `gpu` 256-256 MLPs over the min-pooled
LiDAR, the path-distance reward, a privileged critic, a 5 m goal scale and R_clear (see their
docstrings). `small` is the `cpu` preset at 4 M
steps per policy, a few minutes each on a 2-core CPU and 2 % of the paper's training; `full` is
the paper's 2e8 steps per policy, for a GPU.

A seed sweep (`train_sweep`) trains every seed of one arena in one compiled program:
`jax.vmap` over `Trainer.init` and `Trainer.chunk`, the seeds' states stacked on a leading
axis. Seed s starts from `jax.random.PRNGKey(s)`, as `python -m mjxnav.train --seed s` does.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import functools
import json
import math
import platform
import sys
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from mjxnav import scenarios as registry
from mjxnav.config import (ArenaConfig, TrainConfig, override, parse_arena_mix, preset, to_dict,
                           validate)

RESULTS_DIR = Path(__file__).resolve().parent / "results"
"""Default parent of each experiment's output folder (`results/<name>/`)."""


@dataclasses.dataclass(frozen=True)
class Budget:
    """One training and evaluation budget of the experiments: a preset and what it changes."""

    name: str
    preset: str
    """mjxnav preset the training config starts from."""
    overrides: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    """Dotted config fields changed from the preset (`mjxnav.config.override`)."""
    note: str = ""

    def config(self) -> TrainConfig:
        """The preset with the overrides, before an experiment picks the scenario and seed."""
        return override(preset(self.preset), self.overrides)

    def describe(self) -> dict:
        """For a results file: the budget and what it comes to (backend, envs, steps, trials)."""
        cfg = self.config()
        return {"name": self.name, "preset": self.preset, "overrides": dict(self.overrides),
                "note": self.note, "backend": cfg.env.backend, "num_envs": cfg.ppo.num_envs,
                "total_timesteps": cfg.ppo.total_timesteps, "eval_trials": cfg.eval_trials}


BUDGETS = {
    "tiny": Budget("tiny", "tiny", {"ppo.num_minibatches": 2, "ppo.total_timesteps": 512},
                   note="seconds on a CPU; checks that the pipeline runs (tests, CI notebooks)"),
    "small": Budget("small", "cpu", {"ppo.total_timesteps": 4_000_000},
                    note="a 2-core CPU in minutes per policy; 2 % of the paper's 2e8 steps"),
    "full": Budget("full", "gpu", {"eval_trials": 100},
                   note="the paper's 2e8 steps per policy; for a GPU"),
}


BACKENDS = ("mjx", "rigid")


def get_budget(name: str, backend: str | None = None) -> Budget:
    """BUDGETS[name]; with `backend`, the same budget on that simulation backend (the `full`
    budget's GPU runs here used `rigid`: 4-5x the steps/s of `mjx`, the same policies to within
    the seeds' spread, `experiments/results/recipe/h100_2e8/`)."""
    if name not in BUDGETS:
        raise ValueError(f"--budget must be one of {', '.join(BUDGETS)} (got {name!r})")
    budget = BUDGETS[name]
    if backend is None or backend == budget.config().env.backend:
        return budget
    if backend not in BACKENDS:
        raise ValueError(f"--backend must be one of {', '.join(BACKENDS)} (got {backend!r})")
    return dataclasses.replace(budget, overrides={**budget.overrides, "env.backend": backend},
                               note=f"{budget.note}; on the {backend} backend")


def train_config(budget: Budget, arena: str, seed: int = 0) -> TrainConfig:
    """The exact TrainConfig of `budget` in `arena` (a scenario name or weighted mix)."""
    cfg = budget.config()
    env = dataclasses.replace(cfg.env, scenario=arena)
    names, _ = parse_arena_mix(arena)
    if any(registry.get(n).places_cylinders for n in names):
        # The cpu preset's arena settings are trimmed for cylinder-free arenas.
        env = dataclasses.replace(env, arena=ArenaConfig())
    return validate(dataclasses.replace(cfg, env=env, seed=seed, progress=False))


MAX_TRIALS = 1_000_000
"""Most trials per scenario an experiment's command line takes (a million batched flights)."""


def parse_seeds(text: str) -> list[int]:
    """"0,1,2" -> [0, 1, 2]; raises ValueError on anything else."""
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise ValueError(f"--seeds must be comma-separated integers (got {text!r})") from None
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0 or max(seeds) >= 2**31:
        raise ValueError(f"--seeds must list distinct integers in [0, 2**31) (got {text!r})")
    return seeds


def check_scenario(name: str, flag: str = "--scenario") -> str:
    """`name` if it names a registered scenario; else a ValueError naming the flag and the choices."""
    from mjxnav import scenarios as registry

    if not registry.is_registered(name):
        raise ValueError(f"{flag} must be one of {', '.join(registry.names())} (got {name!r})")
    return name


def experiment_parser(name: str, doc: str, seeds: str = "0,1,2",
                      seeds_help: str = "comma-separated training seeds") -> argparse.ArgumentParser:
    """The command line every experiment shares: --budget, --seeds, --out, --runs, --trials."""
    p = argparse.ArgumentParser(prog=f"python -m experiments.{name}", description=doc.split("\n\n")[0])
    p.add_argument("--budget", default="small", help=f"one of {', '.join(BUDGETS)}")
    p.add_argument("--seeds", default=seeds, help=seeds_help)
    p.add_argument("--out", default=None, help=f"output folder (default experiments/results/{name})")
    p.add_argument("--runs", default=None, help="where trained policies go (default OUT/runs)")
    p.add_argument("--trials", type=int, default=None, help="trials per scenario (default: the budget's)")
    p.add_argument("--backend", default=None, choices=BACKENDS,
                   help="simulation backend of training and evaluation (default: the budget's)")
    return p


def check_common_args(args: argparse.Namespace) -> list[int]:
    """Validates the shared options (ValueError naming the flag); returns the parsed seeds."""
    get_budget(args.budget, getattr(args, "backend", None))
    seeds = parse_seeds(args.seeds)
    if args.trials is not None and not 1 <= args.trials <= MAX_TRIALS:
        raise ValueError(f"--trials must be a whole number in [1, {MAX_TRIALS}] (got {args.trials})")
    return seeds


def arena_folder_name(arena: str) -> str:
    """A scenario name or mix as a folder name ("6x6:1,9x9:1" -> "6x61+9x91")."""
    return arena.replace(':', '').replace(',', '+')


def is_sweep_folder(path: str | Path) -> bool:
    """Whether `path` is a finished `python -m mjxnav.sweep` folder (config.json, members/)."""
    path = Path(path)
    return (path / "config.json").is_file() and (path / "members").is_dir()


def sweep_folder(policies_dir: str | Path, arena: str) -> Path | None:
    """The `mjxnav.sweep` folder of `arena` in `policies_dir`: `policies_dir/<arena>/`, else
    `policies_dir` itself; None if neither is one."""
    root = Path(policies_dir)
    return next((f for f in (root / arena_folder_name(arena), root) if is_sweep_folder(f)), None)


def load_policies(policies_dir: str | Path, arena: str, seeds: Sequence[int]) -> list:
    """(seed, Policy) for each of `seeds` that `policies_dir` holds, looked for in this order:

    - `policies_dir` itself a policy folder: that one policy, for the first seed;
    - `policies_dir/<arena>/` (or `policies_dir` itself) a finished `mjxnav.sweep` folder:
      its members `seed<s>/` (a sweep of seeds only, as the GPU runs of `--budget full` are);
    - `policies_dir/<arena>-seed<s>/` policy folders (as `train_sweep` saves them).
    """
    from mjxnav.learn.checkpoint import POLICY_JSON, load_policy

    root = Path(policies_dir)
    if (root / POLICY_JSON).is_file():
        return [(seeds[0], load_policy(root))]
    folder = sweep_folder(root, arena)
    if folder is not None:
        return [(seed, load_policy(folder / "members" / f"seed{seed}")) for seed in seeds
                if (folder / "members" / f"seed{seed}" / POLICY_JSON).is_file()]
    found = []
    for seed in seeds:
        path = root / f"{arena_folder_name(arena)}-seed{seed}"
        if path.is_dir():
            found.append((seed, load_policy(path)))
    return found


def sweep_history(policies_dir: str | Path, arena: str, seeds: Sequence[int]) -> dict | None:
    """The training history (`Sweep.history`'s layout: env_steps (C,), metric -> (C, S)) of the
    `mjxnav.sweep` folder that `load_policies` finds for `arena`, restricted to `seeds`, with
    its periodic held-out evaluations under "eval"; None if the policies are not a sweep's."""
    folder = sweep_folder(policies_dir, arena)
    if folder is None or not (folder / "curves.json").is_file():
        return None
    curves = load_json(folder / "curves.json")
    names = list(curves["members"])
    cols = [names.index(f"seed{s}") for s in seeds if f"seed{s}" in names]
    pick = lambda rows: [[row[c] for c in cols] for row in rows]  # noqa: E731
    history = {"env_steps": list(curves["env_steps"]),
               **{k: pick(curves["train"][k]) for k in HISTORY_METRICS if k in curves["train"]}}
    ev = curves.get("eval") or {}
    if ev.get("env_steps"):
        history["eval"] = {"env_steps": list(ev["env_steps"]),
                           **{r: pick(ev[r]) for r in ("success", "collision", "timeout")}}
    return history


def sweep_timing(policies_dir: str | Path, arena: str) -> dict | None:
    """compile/train/eval seconds, device and versions of the `mjxnav.sweep` folder that
    `load_policies` finds for `arena` (from its results.json and config.json); None if none."""
    folder = sweep_folder(policies_dir, arena)
    if folder is None or not (folder / "results.json").is_file():
        return None
    res = load_json(folder / "results.json")
    cfg = load_json(folder / "config.json")
    return {"folder": folder.name, "timing": res.get("timing"), "device": cfg.get("device"),
            "versions": cfg.get("versions"), "command": cfg.get("argv") or cfg.get("command")}


def log(message: str) -> None:
    """A timestamped progress line on stderr."""
    print(f"[{datetime.datetime.now():%H:%M:%S}] {message}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------- seed sweeps


@dataclasses.dataclass
class Sweep:
    """The trained policies of one arena, one per seed, and how the training went."""

    arena: str
    seeds: list[int]
    config: TrainConfig
    """The training config (its `seed` field is the first seed's)."""
    policies: list
    """mjxnav.learn.checkpoint.Policy per seed."""
    env_steps: int
    """Steps per seed."""
    compile_s: float
    train_s: float
    """Wall time of the whole sweep, compilation included."""
    history: dict
    """Per chunk, per seed: env_steps (C,) and metric name -> (C, S) means over the chunk."""
    nan_seeds: list[int]
    """Seeds whose loss or parameters went non-finite (their policy is the last finite one)."""
    trained_by: dict | None = None
    """For policies loaded from a `mjxnav.sweep` folder: its timing, device, versions, command."""


HISTORY_METRICS = ("episode/success", "episode/collision", "episode/timeout", "episode/reached",
                   "episode/return", "episode/lidar_utilization", "episode/count", "ppo/policy_std")


def train_sweep(config: TrainConfig, seeds: Sequence[int], run_dir: str | Path | None = None,
                progress: Callable[[str], None] | None = log) -> Sweep:
    """Train `config` once per seed, all seeds in one vmapped program: `mjxnav.sweep.run_sweep`
    with one member per seed and no held-out evaluation (the experiments run their own).

    With `run_dir`, each seed's final policy is saved to `run_dir/<arena>-seed<s>/` (policy.npz,
    policy.json; no checkpoints). Returns the policies in memory either way.
    """
    import jax
    import jax.numpy as jnp

    from mjxnav.learn import checkpoint
    from mjxnav.runs import sweep

    seeds = list(seeds)
    members = sweep.make_members(seeds, {})
    result = sweep.run_sweep(config, members, progress, evaluate_every=0, final_eval=False)
    train = result.curves["train"]
    history = {"env_steps": list(result.curves["env_steps"]), **{k: train[k] for k in HISTORY_METRICS}}
    steps = result.timing["env_steps_per_member"]
    networks = result.networks
    policies = []
    for i, seed in enumerate(seeds):
        params = jax.tree.map(lambda x: np.asarray(x[i]), result.params)
        seed_config = dataclasses.replace(config, seed=seed)
        source = f"in memory: {config.env.scenario} seed {seed}"
        if run_dir is not None:
            out = Path(run_dir) / f"{arena_folder_name(config.env.scenario)}-seed{seed}"
            checkpoint.save_policy(out, params, seed_config, {"seed": seed, "env_steps": steps})
            source = str(out / checkpoint.POLICY_ARRAYS)
        params = jax.tree.map(jnp.asarray, params)
        policies.append(checkpoint.Policy(networks, params, config.env, config.ppo, source))
    nan_seeds = sorted(m.seed for m in members if m.name in set(result.nan_members))
    return Sweep(arena=config.env.scenario, seeds=seeds, config=config, policies=policies,
                 env_steps=steps, compile_s=result.timing["compile_s"],
                 train_s=result.timing["train_s"], history=history, nan_seeds=nan_seeds)


def loaded_sweep(config: TrainConfig, arena: str, loaded: list, policies_dir: str | Path) -> Sweep:
    """A `Sweep` of policies trained elsewhere (`load_policies`'s (seed, Policy) list): their own
    env and PPO configs, and, where they come from a `mjxnav.sweep` folder (as the GPU runs of
    `--budget full` do), its curves and timing; 0 steps and seconds where nothing says."""
    seeds = [seed for seed, _ in loaded]
    policies = [policy for _, policy in loaded]
    config = dataclasses.replace(config, env=policies[0].env_config, ppo=policies[0].ppo_config)
    timing = sweep_timing(policies_dir, arena) or {}
    t = timing.get("timing") or {}
    return Sweep(arena=arena, seeds=seeds, config=config, policies=policies,
                 env_steps=int(t.get("env_steps_per_member") or 0),
                 compile_s=float(t.get("compile_s") or 0.0), train_s=float(t.get("train_s") or 0.0),
                 history=sweep_history(policies_dir, arena, seeds) or {}, nan_seeds=[],
                 trained_by=timing or None)


def train_or_load(config: TrainConfig, seeds: Sequence[int], runs_dir: str | Path,
                  policies_dir: str | Path | None = None, budget_name: str = "") -> tuple[Sweep, bool]:
    """(sweep, loaded): `policies_dir`'s policies of `config`'s arena where it has them
    (`load_policies`, `loaded_sweep`), else `seeds` trained here (`train_sweep`, saved to
    `runs_dir`); progress lines either way."""
    arena = config.env.scenario
    loaded = load_policies(policies_dir, arena, seeds) if policies_dir else []
    if loaded:
        log(f"loaded {len(loaded)} {arena} policies from {policies_dir}; evaluating")
        return loaded_sweep(config, arena, loaded, policies_dir), True
    log(f"training {arena}: {len(seeds)} seed(s) x {config.ppo.total_timesteps:,} steps "
        f"({budget_name} budget, {config.env.backend}, {config.ppo.num_envs} envs per seed)")
    sweep = train_sweep(config, seeds, runs_dir)
    log(f"trained {arena} in {sweep.train_s:.0f} s (compile {sweep.compile_s:.0f} s); evaluating")
    return sweep, False


# ------------------------------------------------------------------------------ evaluation


def evaluation_env(env_config):
    """One NavEnv for evaluating every policy trained with `env_config` in any arena.

    An evaluation trial is the first episode from `reset_to(layout)`, so the env's own arena
    only feeds auto-resets after that episode, which evaluation ignores: fixing it to 6x6 lets
    one compiled rollout serve the policies of every training arena. The env is cached per
    config, so experiments run in one process share their compiled rollouts too.
    """
    return _evaluation_env(dataclasses.replace(env_config, scenario="6x6"))


@functools.lru_cache(maxsize=4)
def _evaluation_env(env_config):
    from mjxnav.task.env import NavEnv

    return NavEnv(env_config)


def evaluate_sweep(sweep: Sweep, scenarios: Sequence[str], trials: int, seed: int, env=None,
                   jitter_m: float = 0.0, keep_rollouts: int = 1):
    """Evaluate every seed's policy of a sweep on `scenarios` (held-out layouts, policy mean).

    Returns (per_seed, rollouts): per_seed[i][scenario] is `mjxnav.evaluate.summarize`'s dict
    for seed i; rollouts[scenario] holds the first `keep_rollouts` seeds' Rollouts.
    """
    from mjxnav import evaluation

    env = env or evaluation_env(sweep.config.env)
    per_seed, rollouts = [], {name: [] for name in scenarios}
    for i, policy in enumerate(sweep.policies):
        summaries, rolls = evaluation.evaluate(policy, tuple(scenarios), trials, seed, True, jitter_m, env=env)
        per_seed.append(summaries)
        if i < keep_rollouts:
            for name in scenarios:
                rollouts[name].append(rolls[name])
    return per_seed, rollouts


def stack_trials(rollouts: Sequence) -> object:
    """One Rollout holding the trials of several (e.g. one trial per seed), in order; the LiDAR
    record (trial 0's) is the first rollout's."""
    import jax

    from mjxnav.evaluation.outcomes import Rollout

    cat = lambda axis: (lambda *xs: np.concatenate([np.asarray(x) for x in xs], axis=axis))  # noqa: E731
    first = rollouts[0]
    return Rollout(
        layouts=jax.tree_util.tree_map(cat(0), *[r.layouts for r in rollouts]),
        position=cat(1)(*[r.position for r in rollouts]),
        velocity=cat(1)(*[r.velocity for r in rollouts]),
        alive=cat(1)(*[r.alive for r in rollouts]),
        ranges=np.asarray(first.ranges),
        outcome={k: cat(0)(*[r.outcome[k] for r in rollouts]) for k in first.outcome},
        yaw=(None if any(r.yaw is None for r in rollouts)
             else cat(1)(*[r.yaw for r in rollouts])),
    )


_T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262}


def aggregate(per_seed: Sequence[dict]) -> dict:
    """Figures of one (policy arena, scenario) over seeds, from `summarize` dicts (one per seed).

    Rates: `<r>_rate` the mean over seeds (= the pooled rate: every seed has as many trials),
    `<r>_rate_seeds` each seed's rate, `<r>_ci95` the 95 % Wilson interval of the pooled
    seeds x trials (binomial noise only), `<r>_ci95_seeds` a 95 % Student-t interval of the
    seed mean (seed-to-seed spread; None for one seed). Other figures: the mean over seeds
    (of the seeds where defined) and `<name>_seeds`.
    """
    from mjxnav.evaluation.stats import wilson_interval

    n = int(per_seed[0]["trials"])
    s = len(per_seed)
    out: dict = {"seeds": s, "trials_per_seed": n}
    for rate in ("success", "collision", "timeout", "reached"):
        values = [float(d[f"{rate}_rate"]) for d in per_seed]
        k = int(round(sum(v * n for v in values)))
        out[f"{rate}_rate"] = float(np.mean(values))
        out[f"{rate}_rate_seeds"] = values
        out[f"{rate}_ci95"] = list(wilson_interval(k, n * s))
        if s > 1:
            half = _T95.get(s - 1, 1.96) * float(np.std(values, ddof=1)) / math.sqrt(s)
            out[f"{rate}_ci95_seeds"] = [max(0.0, out[f"{rate}_rate"] - half),
                                         min(1.0, out[f"{rate}_rate"] + half)]
        else:
            out[f"{rate}_ci95_seeds"] = None
    for name in ("lidar_utilization", "time_to_goal_s", "path_length_m", "mean_speed_mps",
                 "max_speed_mps", "min_clearance_m", "return"):
        values = [d.get(name) for d in per_seed]
        defined = [v for v in values if v is not None]
        out[name] = float(np.mean(defined)) if defined else None
        out[f"{name}_seeds"] = values
    return out


def pct(rate: float | None, ci=None) -> str:
    """"42 % [33, 52]" from a rate in [0, 1] and an optional interval."""
    if rate is None:
        return "-"
    text = f"{100 * rate:.0f} %"
    if ci is not None:
        text += f" [{100 * ci[0]:.0f}, {100 * ci[1]:.0f}]"
    return text


# -------------------------------------------------------------------------------- outputs


def run_record(budget: Budget, seeds: Sequence[int], argv: Sequence[str] | None = None) -> dict:
    """Budget, seeds, machine, versions and command of an experiment run."""
    from mjxnav.learn.checkpoint import device_info, versions

    return {
        "budget": budget.describe(),
        "seeds": list(seeds),
        "machine": {**device_info(), "python": platform.python_version()},
        "versions": versions(),
        "argv": list(sys.argv if argv is None else argv),
        "started": datetime.datetime.now().isoformat(timespec="seconds"),
    }


def config_record(config: TrainConfig) -> dict:
    """A training config as recorded in results (seed left out: the seeds are listed apart)."""
    doc = to_dict(config)
    doc.pop("seed", None)
    doc.pop("run_dir", None)
    return doc


def write_outputs(out_dir: str | Path, doc: dict, markdown: str) -> list[Path]:
    """results.json and results.md in out_dir, created if missing (atomic writes); returns their
    paths."""
    from mjxnav.learn.checkpoint import atomic_write, atomic_write_json, jsonable

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out_dir / "results.json", jsonable(doc))
    atomic_write(out_dir / "results.md", (markdown.rstrip() + "\n").encode())
    return [out_dir / "results.json", out_dir / "results.md"]


def save_paths(path: str | Path, rollouts: dict, max_trials: int = 12, every: int = 2) -> Path:
    """A compact npz of flown paths for notebooks: per key `<name>/xy` (T', n, 2) float32 every
    `every` steps, `<name>/alive` (T', n), `<name>/outcome` (n,) (0 success, 1 collision,
    2 timeout), `<name>/start` and `<name>/goal` (n, 2), for the first `max_trials` trials.
    The layouts themselves are not stored: `mjxnav.evaluate.scenario_layouts` rebuilds them
    from the scenario, trial count and seed recorded in results.json."""
    from mjxnav.learn.checkpoint import atomic_write
    from mjxnav.viz.plots import trial_outcomes

    import io

    arrays = {}
    for name, rollout in rollouts.items():
        n = min(max_trials, np.asarray(rollout.alive).shape[1])
        arrays[f"{name}/xy"] = np.asarray(rollout.position)[::every, :n, :2].astype(np.float32)
        arrays[f"{name}/alive"] = np.asarray(rollout.alive)[::every, :n]
        codes = {"success": 0, "collision": 1, "timeout": 2}
        arrays[f"{name}/outcome"] = np.array([codes[o] for o in trial_outcomes(rollout.outcome)[:n]], np.int8)
        arrays[f"{name}/start"] = np.asarray(rollout.layouts.start)[:n].astype(np.float32)
        arrays[f"{name}/goal"] = np.asarray(rollout.layouts.goal)[:n].astype(np.float32)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write(path, buf.getvalue())
    return Path(path)


def load_json(path: str | Path) -> dict:
    return json.loads(Path(path).read_text())
