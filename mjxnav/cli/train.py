"""`python -m mjxnav.train`: train a navigation policy with PPO.

    python -m mjxnav.train                         # preset picked for the machine (gpu or cpu)
    python -m mjxnav.train --preset paper --scenario 9x9 --seed 3 --run-dir runs/paper9
    python -m mjxnav.train --ppo.num-envs 1024 --env.lidar.noise-std-m 0.02
    python -m mjxnav.train --preset gpu-dr        # gpu, with per-episode domain randomization
    python -m mjxnav.train --env.randomization.mass -0.2 0.2 --env.randomization.obs-latency 0 3
    python -m mjxnav.train --resume runs/paper9    # continue a stopped run exactly
    python -m mjxnav.train --preset gpu --init-policy runs/dagger --ppo.actor-frozen-iterations 5

Every field of `mjxnav.config.TrainConfig` can be set as `--section.field value` (see
`--help`); `--preset` (paper, gpu, cpu, tiny, gpu-dr, cpu-dr) picks the starting values,
`--scenario` is short for `--env.scenario` (`--arena`, its name before, still works but is
deprecated). `--init-policy DIR` (`TrainConfig.init_policy`) starts PPO from a saved policy's
actor and log-std (a `python -m mjxnav.distill` student, say) with a fresh critic; a policy
whose observation or actor differs from the config's is refused with one line, and
`--ppo.actor-frozen-iterations N` trains the critic alone for the first N iterations.
Compiled programs are kept in JAX's persistent compilation cache (on an accelerator by default), so a second run of the same config skips most of its compilation: `--compile-cache
DIR` picks the folder (default `~/.cache/mjxnav/xla`), `--no-compile-cache` turns it off
(`mjxnav.cli.compile_cache`). A run directory holds config.json (the full config), meta.json
(versions, device, command line), metrics.jsonl and TensorBoard events (tb/), checkpoints/ (written
atomically), and at the end policy.npz + policy.json (the final policy, see
`mjxnav.learn.checkpoint`) and eval/ (the final evaluation on held-out layouts; eval-2, ... when eval/ holds an
evaluation this training did not write).

Bad input (an unknown preset or arena, an out-of-range value, an unwritable run directory, a
missing or incompatible checkpoint) prints one line and exits with status 2, before anything is
written. A run directory is locked (RUN_DIR/.lock) while a training writes to it: a second
training in it is refused. `--resume` verifies each checkpoint and falls back to the newest one
that loads, saying which one is damaged. A NaN in the loss or the parameters, or a loss or
gradient norm above `divergence_limit`, stops the run with status 3, keeping the last good
checkpoint.

The host loop over compiled chunks is `mjxnav.learn.loop.run_chunks` (shared with `mjxnav.sweep`);
`run` gives it this command's hooks: the NaN / divergence stop, the periodic evaluation, the
metrics.jsonl / TensorBoard record and progress line, and the checkpoint.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import re
import sys
from pathlib import Path

import jax
import tyro

from mjxnav.cli import compile_cache
from mjxnav.config import (
    PRESETS,
    ConfigError,
    TrainConfig,
    from_dict,
    load_config_json,
    preset,
)
from mjxnav.errors import EXIT_NAN, EXIT_USAGE, UsageError
from mjxnav.learn import checkpoint as ckpt
from mjxnav.runs.rundir import (
    _check_writable,
    check_model_timestep,
    check_physics_dt,
    lock_run_dir,
    prepare_run_dir,
    unlock_run_dir,
)
from mjxnav.runs.training import build, run

# -------------------------------------------------------------------------------- options


def default_preset() -> str:
    """`gpu` when JAX sees an accelerator, else `cpu`."""
    return "cpu" if jax.default_backend() == "cpu" else "gpu"


def parse_config_options(base: TrainConfig, args: list[str],
                         prog: str = "python -m mjxnav.train") -> TrainConfig:
    """tyro's parse of the `--section.field` options over `base` (a TrainConfig, or any config
    section: `mjxnav.distill` parses its DistillConfig with it), its boxed error message turned
    into one line (a UsageError); `mjxnav.sweep` parses its options with it too."""

    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            return tyro.cli(type(base), default=base, args=args, prog=prog)
    except SystemExit as e:
        if not e.code:  # --help
            raise
        lines = []
        for line in err.getvalue().splitlines()[1:]:  # below the box's title
            line = re.sub(r"[│╭╮╰╯|]", " ", line).strip()
            if line.startswith("For full helptext"):
                break
            if line and not re.fullmatch(r"[-─━═+\s]+", line):  # not a rule of the box
                lines.append(line)
        message = " ".join(lines) or "could not parse the options (see --help)"
        # A config's own check (in __post_init__) already names the field: drop tyro's preamble.
        message = re.sub(r"^Error parsing [\w.]+: (?=[\w.]+ must )", "", re.sub(r"\s+", " ", message))
        err = io.StringIO()  # nothing of the box is shown
        raise UsageError(re.sub(r"\s+", " ", message)) from None
    finally:
        sys.stderr.write(err.getvalue())


def parse_args(argv: list[str] | None) -> tuple[TrainConfig, str, Path | None]:
    """(config, preset name, resume dir or None) from the command line."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--preset", default=None)
    pre.add_argument("--scenario", default=None)
    pre.add_argument("--arena", default=None)  # deprecated alias of --scenario
    pre.add_argument("--resume", default=None)
    known, rest = pre.parse_known_args(argv)
    if any(a in ("-h", "--help") for a in rest):
        print(__doc__)
        print("options: --preset {" + ",".join(PRESETS) + "}  --scenario NAME  --resume RUN_DIR\n")
    if known.arena is not None:
        print("note: --arena is deprecated, use --scenario (short for --env.scenario)", file=sys.stderr)
        if known.scenario is not None and known.scenario != known.arena:
            raise UsageError(f"--arena {known.arena} and --scenario {known.scenario} disagree; "
                             "give --scenario only")
        known.scenario = known.arena
    if known.resume is not None:
        allowed = {"--ppo.total-timesteps", "--ppo.total_timesteps", "--progress", "--no-progress"}
        extra = [a for a in rest if a.startswith("--") and a.split("=")[0] not in allowed]
        if known.preset or known.scenario or extra:
            raise UsageError("--resume takes the run's saved config; only --ppo.total-timesteps "
                             f"may change (got {' '.join([*extra] or ['--preset/--scenario'])})")
        run_dir = Path(known.resume)
        config_path = run_dir / "config.json"
        if not config_path.is_file():
            raise UsageError(f"--resume: {run_dir} is not a run directory (no config.json)")
        saved = load_config_json(config_path, "--resume:")
        try:
            base = from_dict(TrainConfig, saved["config"], "config")
        except KeyError as e:
            raise UsageError(f"--resume: {config_path} is damaged and cannot be read "
                             f"(no {e} entry)") from None
        except ConfigError as e:
            raise UsageError(f"--resume: {config_path} is damaged and cannot be read ({e})") from None
        cfg = parse_config_options(base, rest)
        return check_model_timestep(cfg), saved.get("preset", "?"), run_dir
    _peek_physics_dt(rest)
    name = known.preset or default_preset()
    base = preset(name)
    if known.scenario is not None:
        base = dataclasses.replace(base, env=dataclasses.replace(base.env, scenario=known.scenario))
    cfg = parse_config_options(base, rest)
    return check_model_timestep(cfg), name, None


def _peek_physics_dt(args: list[str]) -> None:
    """Check an `--env.physics-dt-s` option against the model before tyro builds the config."""
    peek = argparse.ArgumentParser(add_help=False)
    peek.add_argument("--env.physics-dt-s", "--env.physics_dt_s", dest="dt", default=None)
    text = peek.parse_known_args(args)[0].dt
    try:
        value = float(text) if text is not None else None
    except ValueError:
        return  # tyro names the bad number
    if value is not None:
        check_physics_dt(value)


def main(argv: list[str] | None = None) -> int:
    run_dir, locked = None, False
    try:
        argv, cache_choice = compile_cache.pop_flags(sys.argv[1:] if argv is None else list(argv))
        compile_cache.enable(cache_choice)
        cfg, preset_name, resume_dir = parse_args(argv)
        if cfg.distributed:
            jax.distributed.initialize()
        # every check that needs the model (and the init policy), before anything is written
        built = build(cfg, init_policy=resume_dir is None)
        writer = jax.process_index() == 0
        if resume_dir is not None:
            run_dir = resume_dir
            if writer:
                lock_run_dir(run_dir)
                locked = True
                _check_writable(run_dir / ckpt.CHECKPOINT_DIR, "checkpoint folder")
        else:
            run_dir = prepare_run_dir(cfg, preset_name, lock=writer)
            locked = writer
        run(cfg, run_dir, preset_name, resume=resume_dir is not None, built=built)
    except (UsageError, ckpt.CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except FloatingPointError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_NAN
    except OSError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        if run_dir is None:
            print("\ninterrupted before the run started; nothing was written", file=sys.stderr)
        else:
            print(f"\ninterrupted; resume with --resume {run_dir} from the last checkpoint",
                  file=sys.stderr)
        return 130
    finally:
        if locked:
            unlock_run_dir(run_dir)
    return 0
