"""`python -m mjxnav.sweep`: train N members at once, one vmapped program, and compare them.

    python -m mjxnav.sweep --preset gpu --seeds 0,1,2 --ppo.num-envs 4096
    python -m mjxnav.sweep --preset cpu --seeds 0,1 --set ppo.learning_rate=3e-4,1e-3 \
        --set env.reward.k_obs=-5,-10 --out runs/lr-sweep
    python -m mjxnav.sweep --resume runs/lr-sweep      # continue a stopped sweep exactly

Members are the grid of `--seeds` and every `--set FIELD=V1,V2,...`: here 2 seeds x 2 rates x 2
collision weights = 8 members. A member starts from `jax.random.PRNGKey(seed)`, as
`python -m mjxnav.train --seed SEED` does, so a one-member sweep of seed s with no `--set` trains
what that command trains (the same config, the same keys, the same numbers up to the order of
floating-point sums). `--set` takes the fields a run keeps as arrays: the PPO settings of
`mjxnav.learn.ppo.HYPERPARAMS` (ppo.learning_rate, ppo.entropy_coef, ppo.clip_epsilon,
ppo.gae_lambda, ppo.gamma, ppo.value_coef) and the reward fields `mjxnav.task.rewards.WEIGHTS`
(env.reward.k_dis, ..., env.reward.k_clear, and the thresholds env.reward.speed_max_mps,
env.reward.clear_margin_m and env.reward.clear_lookahead_s), and the layout curriculum's
env.curriculum.replay_prob (`--set env.curriculum.replay_prob=0,0.5`: the member at 0 draws
every layout fresh, as with the curriculum off), and ppo.collision_budget
(`mjxnav.learn.constraint`; every member then runs with a budget, 1 never binding). Anything structural (network widths, env counts,
the arena, the critic's inputs) is one config for every member: set it with
`--section.field value` as for `mjxnav.train`, and run another sweep to compare it.

Every member has `ppo.num_envs` environments of its own; all members step in one
`jax.vmap(Trainer.chunk)`, compiled once, driven by the host loop of `mjxnav.train`
(`mjxnav.learn.loop.run_chunks`). Between chunks the host logs, and every
`eval_every_chunks` chunks (and at the end) evaluates each member's policy mean on
`eval_trials` held-out layouts of `eval_scenario` (the `eval_seed` stream, disjoint from
training). The folder `--out` receives:

- `config.json` (at the start): the base config, the members and the grid of seeds and values
  they come from, versions, device, command line;
- `checkpoints/ckpt_<iteration>.npz`, every `checkpoint_every_chunks` chunks and at the end (the
  newest two kept): the whole vmapped state (`SweepState`: every member's parameters, Adam
  state, environments and keys, and its last finite parameters), and in its metadata the
  curves so far, the non-finite members and the time so far, written atomically
  (`mjxnav.learn.checkpoint`);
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
import math
import sys
from pathlib import Path

from mjxnav.cli import compile_cache
from mjxnav.cli.train import default_preset, parse_config_options
from mjxnav.config import (
    ConfigError,
    preset,
)
from mjxnav.errors import EXIT_STOPPED, EXIT_USAGE, UsageError
from mjxnav.learn import checkpoint as ckpt
from mjxnav.learn import loop
from mjxnav.runs.rundir import lock_run_dir, unlock_run_dir
from mjxnav.runs.sweep import (
    SWEEPABLE,
    load_sweep,
    make_members,
    member_config,
    run_sweep,
)
from mjxnav.runs.sweep_report import aggregate, markdown, sweep_record, write_outputs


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


# ------------------------------------------------------------------------------ command line


def parse_args(argv):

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
    config = dataclasses.replace(config, progress=False)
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


def _lock(out: Path, create: bool, held: list[Path]) -> None:
    """Take the folder's lock (`mjxnav.runs.rundir.lock_run_dir`, the one a training takes), so
    that no second sweep or resume writes there while this one runs."""
    if create:
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise ConfigError(f"--out {out} is not writable: {e.strerror or e}") from None
    lock_run_dir(out, what="sweep")
    held.append(out)


def main(argv=None) -> int:
    held: list[Path] = []
    try:
        return _main(sys.argv[1:] if argv is None else list(argv), held)
    finally:
        for out in held:
            unlock_run_dir(out)


def _main(argv: list[str], held: list[Path]) -> int:
    try:
        argv, cache_choice = compile_cache.pop_flags(argv)
        compile_cache.enable(cache_choice)
        folder = resume_folder(argv)
        if folder is None:
            config, members, out = parse_args(argv)
            _lock(out, create=True, held=held)
            if (out / "results.json").exists():
                raise ConfigError(f"--out {out} already holds a sweep's results; choose another folder")
            if (out / "config.json").exists():
                raise ConfigError(f"--out {out} already holds a sweep: continue it with --resume {out}, "
                                  "or choose another folder")
            command = ["python -m mjxnav.sweep", *argv]
        else:
            out = folder
            load_sweep(folder)  # what is wrong with the folder, before its lock is touched
            _lock(out, create=False, held=held)
            config, members, command = load_sweep(folder)  # again: it may have finished meanwhile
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
