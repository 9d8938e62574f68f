"""Batched, reproducible evaluation of a policy on named scenarios.

Each trial is the first episode of one environment: `trials` layouts are drawn from the
scenario with keys derived from `seed` and the scenario's name (so they are held out from
training, whose layouts come from the training seed), every environment starts with
`NavEnv.reset_to(layout)`, and all of them fly `episode_steps` steps in one `lax.scan`
(`mjxnav.learn.rollout.rollout`), by which time every first episode has ended. Actions are the policy
mean (deterministic, the default) or samples.

Per scenario it reports success, collision and timeout rates with 95 % Wilson intervals, time
to the first goal reach (over the trials that reached it), path length, mean and maximum
speed, minimum clearance between the footprint and any obstacle, and LiDAR utilization (the
share of beams returning under the maximum range, averaged over the flights), and the heading
drift: per trial the largest turn of the heading away from its start (`heading_drift_deg`;
the controller holds the start heading, and in aggressive flight it drifts), as its mean, 90th
percentile and maximum over the trials.

Every failed trial also gets exactly one failure class (`FAILURE_CLASSES`, computed from the
recorded positions and the layout by `failure_classes`), reported as `failure/<class>_rate`
(a share of all trials, so the classes sum to 1 - success rate) with Wilson intervals. Across
the classes, `collision_unseen_rate` counts the collisions whose contact point lay outside the
LiDAR's 270-degree fan at contact (the rear blind sector): the obstacle hit was not in the scan,
which separates a policy that ignores what it sees from one that backs or slides into what it
can no longer see (its observation has no memory).

Anything with the `Actor` interface flies the same harness: a trained `Policy` (wrapped in
`PolicyActor`) or one of the reference planners of `mjxnav.evaluation.planners`.

`python -m mjxnav.evaluate --policy RUN_DIR` (or `--planner privileged|lidar|privileged-dynamic|lidar-dynamic`) writes
DIR/results.json, DIR/results.md, the figures of `mjxnav.viz.plots` and, per scenario with
failures, `<scenario>_failures.png` (a few example flights of each failure class). The default
DIR is RUN_DIR/eval, or, when that already holds an evaluation (the training run's own, say),
the first free RUN_DIR/eval-2, eval-3, ...: nothing is replaced unless `--out` names it.

`--perturb NAME=VALUE` (repeatable) flies under fixed perturbations of
`EnvConfig.randomization` (`mjxnav.task.randomize`): `--perturb lidar_noise=0.05 --perturb
obs_latency=2 --perturb mass=0.15 --perturb gust=1.0`; `NAME=LOW:HIGH` draws each trial's value
from the range instead. They replace the ranges a policy was trained with (`--preset gpu-dr`),
under which it flies otherwise; `--perturb off` flies it nominally. `python -m
experiments.robustness` sweeps the magnitudes.

`--obs-frame world|heading` flies a policy with the other frame of `EnvConfig.obs_frame` than
its own (goal offset, velocity and action in the world or the vehicle's heading frame): a
world-frame policy flown in the heading frame sees and does the same at yaw 0, and becomes
indifferent to a heading offset (`--perturb yaw_offset_deg=20`).

`--collision-prevention DIST_M[:DELAY_S]` flies it (or a planner) through the LiDAR velocity
limiter of `mjxnav.sim.safety` (`EnvConfig.collision_prevention`, after PX4's Collision
Prevention): the command's speed toward what the scan sees is limited so that the vehicle
stops DIST_M from it, allowing DELAY_S (default 0.4 s) for the controller's lag; `off` flies a
policy trained with the limiter without it.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path

import numpy as np

from mjxnav import io_safe
from mjxnav import scenarios as registry
from mjxnav.cli import compile_cache
from mjxnav.config import (
    RANDOMIZATION_LIMITS,
    ArenaConfig,
    CollisionPreventionConfig,
    EnvConfig,
    LidarConfig,
    RandomizationConfig,
    check_randomization_range,
    to_dict,
)
from mjxnav.errors import check_count, check_seed
from mjxnav.evaluation import check_trials_fit, planners_dynamic
from mjxnav.evaluation.outcomes import FAILURE_CLASSES
from mjxnav.evaluation.report import evaluate, markdown_table, write_results
from mjxnav.learn.checkpoint import (
    CheckpointError,
    load_policy,
    probe_writable,
)
from mjxnav.task.env import NavEnv
from mjxnav.task.observation import FRAMES
from mjxnav.viz import plots

# ------------------------------------------------------------------------------------ CLI


def parse_scenarios(text: str) -> tuple[str, ...]:
    """The scenario names of a comma-separated `--scenarios` value; ValueError (one line) if one
    is unknown or none is given."""
    scenarios = tuple(s.strip() for s in text.split(",") if s.strip())
    if not scenarios or not all(map(registry.is_registered, scenarios)):
        raise ValueError(f"--scenarios must list names from {', '.join(registry.names())} (got {text!r})")
    return scenarios


def _parse(argv):
    p = argparse.ArgumentParser(prog="python -m mjxnav.evaluate", description=__doc__.split("\n\n")[0])
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--policy", help="run directory, policy.json/policy.npz or checkpoint")
    who.add_argument("--planner", choices=tuple(planners_dynamic.PLANNERS),
                     help="fly a reference planner instead of a policy: privileged, lidar "
                          "(mjxnav.evaluation.planners) or, for moving obstacles, "
                          "privileged-dynamic, lidar-dynamic, oracle-dynamic (the obstacles' future known; "
                          "mjxnav.evaluation.planners_dynamic)")
    p.add_argument("--planner-set", action="append", default=[], metavar="FIELD=VALUE",
                   help="set a field of the --planner's dataclass (repeatable), e.g. "
                   "--planner-set margin_m=0.05 (the fields: mjxnav.evaluation.planners and "
                   "planners_dynamic; python -m experiments.tune_planner picks them)")
    p.add_argument("--scenarios", default=",".join(registry.default_names()),
                   help="comma-separated scenario names (default: all)")
    p.add_argument("--trials", type=int, default=100, help="trials per scenario (default 100)")
    p.add_argument("--seed", type=int, default=0, help="seed of the evaluation layouts and noise")
    p.add_argument("--out", default=None, help="output folder (default: POLICY_RUN_DIR/eval, or "
                   "eval-2, eval-3, ... beside it when eval/ already holds results; "
                   "eval-<planner> for a planner)")
    p.add_argument("--stochastic", action="store_true", help="sample actions instead of the mean")
    p.add_argument("--jitter-m", type=float, default=0.0, help="jitter start positions by +- this")
    p.add_argument("--backend", choices=("mjx", "rigid"), default=None,
                   help="physics backend (default: the policy's own; mjx for a planner)")
    p.add_argument("--perturb", action="append", default=[], metavar="NAME=VALUE",
                   help="fly under a perturbation (repeatable): NAME a field of "
                   "EnvConfig.randomization (" + ", ".join([*RANDOMIZATION_LIMITS, "lidar_ground_hits"])
                   + "), VALUE a fixed value or LOW:HIGH, a range drawn per trial; e.g. "
                   "lidar_noise=0.05 obs_latency=2 mass=0.15 gust=1.0 (see mjxnav.task.randomize); "
                   "they replace the ranges a policy was trained with, which apply otherwise "
                   "(--perturb off: none)")
    p.add_argument("--obs-frame", choices=FRAMES, default=None,
                   help="frame of the goal offset, velocity and action (EnvConfig.obs_frame; "
                   "default: the policy's own, world for a planner)")
    p.add_argument("--collision-prevention", default=None, metavar="DIST_M[:DELAY_S]",
                   help="fly through the LiDAR velocity limiter of mjxnav.sim.safety (PX4's Collision "
                   "Prevention) stopping DIST_M from obstacles (measured from the LiDAR; "
                   "DELAY_S its CP_DELAY, default 0.4), or 'off' (default: the policy's own "
                   "setting, off for a planner)")
    p.add_argument("--max-cylinders", type=int, default=None, metavar="N",
                   help="cylinder slots of the evaluation arena (ArenaConfig.max_cylinders; "
                   "default: the standard 8, which caps clutter and dynamic at 8 cylinders; "
                   "12 gives dynamic its whole 4-12)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    args = p.parse_args(argv)
    args.arena = (ArenaConfig() if args.max_cylinders is None
                  else ArenaConfig(max_cylinders=args.max_cylinders))
    scenarios = parse_scenarios(args.scenarios)
    check_count(args.trials, "--trials")
    check_seed(args.seed)
    if not (args.jitter_m >= 0 and math.isfinite(args.jitter_m)):
        raise ValueError(f"--jitter-m must be a finite number >= 0 (got {args.jitter_m})")
    args.randomization = parse_perturbations(args.perturb)
    if args.planner_set and not args.planner:
        raise ValueError("--planner-set sets a planner's fields: it needs --planner")
    args.planner_overrides = (planners_dynamic.parse_overrides(args.planner, args.planner_set,
                                                               "--planner-set ")
                              if args.planner else {})
    args.collision_prevention = parse_collision_prevention(args.collision_prevention)
    return args, scenarios


def parse_collision_prevention(text: str | None) -> CollisionPreventionConfig | None:
    """--collision-prevention's value: None (not given), the limiter off ("off"), or on at
    "DIST_M" or "DIST_M:DELAY_S" with the other fields at their defaults. Raises a ValueError
    naming the option and the allowed values."""
    if text is None:
        return None
    if text.strip().lower() == "off":
        return CollisionPreventionConfig()
    dist_text, _, delay_text = text.partition(":")
    try:
        dist = float(dist_text)
        delay = float(delay_text) if delay_text else CollisionPreventionConfig.delay_s
    except ValueError:
        dist = delay = math.nan
    limit = LidarConfig().range_m
    if not (0 <= dist < limit and 0 <= delay <= 2):
        raise ValueError(f"--collision-prevention must be 'off', DIST_M or DIST_M:DELAY_S with "
                         f"DIST_M in [0, {limit:g}) m and DELAY_S in [0, 2] s (got {text!r})")
    return CollisionPreventionConfig(dist_m=dist, delay_s=delay)


def parse_perturbations(specs, base: RandomizationConfig | None = None) -> RandomizationConfig:
    """`base` (default: all off) with each "NAME=VALUE" or "NAME=LOW:HIGH" applied (VALUE
    fixes it: the range (VALUE, VALUE)); lidar_ground_hits takes 0/1 or true/false; "off"
    turns everything off. Raises a ValueError naming the option, the field and the allowed
    range."""
    cfg = base or RandomizationConfig()
    for spec in specs:
        name, sep, text = spec.partition("=")
        name = name.strip()
        if name == "off" and not sep:
            cfg = RandomizationConfig()
            continue
        if name == "lidar_ground_hits":
            value = {"1": True, "true": True, "0": False, "false": False}.get(text.strip().lower())
            if value is None:
                raise ValueError(f"--perturb lidar_ground_hits must be 0, 1, true or false (got {text!r})")
            cfg = dataclasses.replace(cfg, lidar_ground_hits=value)
            continue
        if not sep or name not in RANDOMIZATION_LIMITS:
            raise ValueError(f"--perturb must be NAME=VALUE with NAME one of "
                             f"{', '.join([*RANDOMIZATION_LIMITS, 'lidar_ground_hits'])} (got {spec!r})")
        integral = isinstance(RANDOMIZATION_LIMITS[name][0], int)
        low, _, high = text.partition(":")
        try:
            pair = tuple((int if integral else float)(x) for x in (low, high or low))
        except ValueError:
            kind = "a whole number" if integral else "a number"
            raise ValueError(f"--perturb {name} must be {kind} or LOW:HIGH (got {text!r})") from None
        check_randomization_range(name, pair, "--perturb ")
        cfg = dataclasses.replace(cfg, **{name: pair})
    return cfg


def _claim_out(out: Path | None, series: Path) -> Path:
    """The output folder, created and locked (`mjxnav.io_safe.lock_folder`) for this evaluation:
    `out` when given, refused if it already holds results or another evaluation is writing it;
    else the first of SERIES, SERIES-2, SERIES-3, ... this process creates (an atomic mkdir, so
    two evaluations started together never share one). An OSError (one line) otherwise."""
    if out is None:
        names = (series if i == 1 else series.with_name(f"{series.name}-{i}") for i in range(1, 10_000))
        try:
            out = io_safe.claim_folder(names)
        except FileExistsError:
            raise OSError(f"{series.parent} holds too many evaluations: pass --out") from None
        except OSError as e:
            raise OSError(f"output folder {series} is not writable: {e.strerror or e}") from None
        if out != series:
            print(f"{series} holds an earlier evaluation: writing {out} beside it (--out to choose)",
                  file=sys.stderr)
    try:
        out.mkdir(parents=True, exist_ok=True)
        io_safe.lock_folder(out)
    except io_safe.LockHeld as e:
        raise OSError(f"--out {out} is being written by another evaluation ({e.holder}): "
                      "choose another folder") from None
    except io_safe.UnsafeOutput:
        raise
    except OSError as e:
        raise OSError(f"output folder {out} is not writable: {e.strerror or e}") from None
    if (out / "results.json").exists():
        io_safe.unlock_folder(out)
        raise OSError(f"--out {out} already holds results: choose another folder (or remove it)")
    try:
        probe_writable(out)  # an unwritable output shows before the evaluation
    except OSError as e:
        io_safe.unlock_folder(out)
        raise OSError(f"output folder {out} is not writable: {e.strerror or e}") from None
    return out


def main(argv=None) -> int:
    try:
        argv, cache_choice = compile_cache.pop_flags(sys.argv[1:] if argv is None else list(argv))
        compile_cache.enable(cache_choice)
        args, scenarios = _parse(argv)
        if args.planner:
            policy = planners_dynamic.make(args.planner, EnvConfig(
                backend=args.backend or "mjx", randomization=args.randomization,
                obs_frame=args.obs_frame or "world",
                collision_prevention=args.collision_prevention or CollisionPreventionConfig()),
                **args.planner_overrides)
            series = Path(f"eval-{args.planner}")
        else:
            policy = load_policy(args.policy)
            if policy.note:
                print(policy.note, file=sys.stderr)
            if args.backend:
                policy = dataclasses.replace(
                    policy, env_config=dataclasses.replace(policy.env_config, backend=args.backend))
            if args.perturb:
                policy = dataclasses.replace(policy, env_config=dataclasses.replace(
                    policy.env_config, randomization=args.randomization))
            if args.obs_frame:
                policy = dataclasses.replace(policy, env_config=dataclasses.replace(
                    policy.env_config, obs_frame=args.obs_frame))
            if args.collision_prevention is not None:
                policy = dataclasses.replace(policy, env_config=dataclasses.replace(
                    policy.env_config, collision_prevention=args.collision_prevention))
            source = Path(args.policy)
            series = (source if source.is_dir() else source.parent) / "eval"
        # The environment `evaluate` would build: the policy's own, on the standard arena.
        own = getattr(policy, "env_config", None) or EnvConfig()
        env = NavEnv(dataclasses.replace(own, arena=args.arena))
        check_trials_fit(env, args.trials, f"--trials {args.trials}")
        out = _claim_out(Path(args.out) if args.out else None, series)
    except (ValueError, CheckpointError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except SystemExit as e:  # argparse's own usage errors
        return int(e.code or 0)
    try:
        return _evaluate_into(out, args, policy, scenarios, env)
    finally:
        io_safe.unlock_folder(out)


def _evaluate_into(out: Path, args, policy, scenarios, env) -> int:
    """Fly the evaluation and write its results and figures into the claimed folder `out`."""
    deterministic = not args.stochastic
    summaries, rollouts = evaluate(policy, scenarios, args.trials, args.seed, deterministic,
                                   args.jitter_m, env=env)
    extra = {"jitter_m": args.jitter_m, "backend": policy.env_config.backend,
             "obs_frame": policy.env_config.obs_frame,
             "collision_prevention": to_dict(policy.env_config.collision_prevention),
             "max_cylinders": env.config.arena.max_cylinders,
             "perturbation": to_dict(args.randomization)}
    if args.planner:
        extra["planner"] = policy.describe()
    try:
        if not args.no_figures:
            for name, rollout in rollouts.items():
                plots.evaluation_figures(rollout, name, out, policy.env_config)
                if np.any(np.asarray(rollout.outcome["failure_class"]) >= 0):
                    plots.save(plots.failures_figure(rollout, FAILURE_CLASSES, name,
                                                     policy.env_config.goal_radius_m),
                               out / f"{name}_failures.png")
        # results.json last: a folder holding it holds a whole evaluation
        write_results(out, summaries, policy, args.trials, args.seed, deterministic, extra)
    except OSError as e:
        print(f"error: cannot write the results to {out}: {e.strerror or e}", file=sys.stderr)
        return 2
    print(markdown_table(summaries))
    print(f"wrote {out / 'results.json'}")
    return 0
