"""`python -m mjxnav.distill`: distill the privileged planner into a LiDAR-only policy (DAgger).

    python -m mjxnav.distill                                   # the gpu preset's student
    python -m mjxnav.distill --preset gpu --distill.iterations 20 \
        --distill.episodes-per-iteration 512 --run-dir runs/dagger
    python -m mjxnav.distill --preset tiny --scenario random --distill.iterations 3
    python -m mjxnav.train --preset gpu --init-policy runs/dagger   # then PPO fine-tunes it

`--preset` (default gpu) gives the student (its `ppo` actor: widths, LiDAR encoder, initial
action std) and the task (`env`: the training scenario, the observation, the episode length);
every `--section.field` of `mjxnav.train` changes them as there, `--scenario` is short for
`--env.scenario`, and `--distill.field value` sets a field of `mjxnav.config.DistillConfig`
(iterations, episodes per iteration, the beta schedule, the ring buffer's iterations, epochs,
minibatch size, learning rate, evaluation interval / trials / seed, seed). `mjxnav.runs.distill`
says what an iteration does. The run directory (`--run-dir`, default
runs/distill-<preset>-<scenario>-s<seed>-<time>) receives config.json (the training config, the
distillation's, the preset), meta.json (versions, device, command line), metrics.jsonl (one
record per iteration and the final evaluation's), policy.npz + policy.json (the student, loaded
unchanged by `mjxnav.evaluate --policy`, `mjxnav.export` and `mjxnav.sim2sim`), eval/ (its
held-out evaluation on `eval_scenario`) and summary.json.

Bad input (an unknown preset or field, an out-of-range value, a run directory that already
holds a run, a moving scenario the planner cannot fly) prints one line and exits with status
2 before anything is written; a non-finite loss exits with status 3.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

from mjxnav.cli import compile_cache
from mjxnav.cli.train import parse_config_options
from mjxnav.config import PRESETS, ConfigError, DistillConfig, TrainConfig, preset
from mjxnav.errors import EXIT_NAN, EXIT_USAGE, UsageError
from mjxnav.learn import checkpoint as ckpt
from mjxnav.resources import TooLarge
from mjxnav.runs import distill as distill_lib
from mjxnav.runs.rundir import check_model_timestep, prepare_run_dir, unlock_run_dir

PROG = "python -m mjxnav.distill"


def split_distill_options(args: list[str]) -> tuple[list[str], list[str]]:
    """(the `--distill.*` options with their values, as DistillConfig's own `--field` options;
    everything else)."""
    mine, rest, into = [], [], None
    for arg in args:
        if arg.startswith("--distill."):
            mine.append("--" + arg.removeprefix("--distill."))
            into = mine
        elif arg.startswith("--"):
            rest.append(arg)
            into = rest
        else:  # a value: it belongs to the option before it
            (into if into is not None else rest).append(arg)
    return mine, rest


def parse_args(argv: list[str]) -> tuple[TrainConfig, DistillConfig, str]:
    """(training config, distillation config, preset name) from the command line."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--preset", default="gpu")
    pre.add_argument("--scenario", default=None)
    known, rest = pre.parse_known_args(argv)
    if any(a in ("-h", "--help") for a in rest):
        print(__doc__)
        print("options: --preset {" + ",".join(PRESETS) + "}  --scenario NAME  "
              "--distill.FIELD VALUE  and any --section.field of mjxnav.train\n")
    mine, rest = split_distill_options(rest)
    base = preset(known.preset)
    if known.scenario is not None:
        base = dataclasses.replace(base, env=dataclasses.replace(base.env, scenario=known.scenario))
    config = check_model_timestep(parse_config_options(base, rest, prog=PROG))
    if config.init_policy:
        raise UsageError("--init-policy is for mjxnav.train (PPO from a policy); the distilled "
                         "student starts fresh")
    distill = parse_config_options(DistillConfig(), mine, prog=PROG)
    return config, distill, known.preset


def main(argv: list[str] | None = None) -> int:
    run_dir = None
    try:
        argv, cache_choice = compile_cache.pop_flags(sys.argv[1:] if argv is None else list(argv))
        compile_cache.enable(cache_choice)
        config, distill, preset_name = parse_args(argv)
        distiller = distill_lib.make_distiller(config, distill)
        distill_lib.check_memory(config, distill, distiller.env)
        run_dir = prepare_run_dir(config, f"distill-{preset_name}")
        distill_lib.run(config, distill, run_dir, preset_name, distiller)
    except (UsageError, ConfigError, TooLarge, ckpt.CheckpointError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except FloatingPointError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_NAN
    except KeyboardInterrupt:
        print("\ninterrupted" + (f"; {run_dir} holds no policy" if run_dir else ""), file=sys.stderr)
        return 130
    finally:
        if run_dir is not None:
            unlock_run_dir(run_dir)
    return 0
