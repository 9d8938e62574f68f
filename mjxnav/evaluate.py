"""Batched, reproducible evaluation of a policy on named scenarios.

Each trial is the first episode of one environment: `trials` layouts are drawn from the
scenario with keys derived from `seed` and the scenario's name (so they are held out from
training, whose layouts come from the training seed), every environment starts with
`NavEnv.reset_to(layout)`, and all of them fly `episode_steps` steps in one `lax.scan`, by which
time every first episode has ended. Actions are the policy mean (deterministic, the default)
or samples.

Per scenario it reports success, collision and timeout rates with 95 % Wilson intervals, time
to the first goal reach (over the trials that reached it), path length, mean and maximum
speed, minimum clearance between the footprint and any obstacle, and LiDAR utilization (the
share of beams returning under the maximum range, averaged over the flights).

`python -m mjxnav.evaluate --policy RUN_DIR` writes DIR/results.json, DIR/results.md and the
figures of `mjxnav.plots`. The default DIR is RUN_DIR/eval, or, when that already holds an
evaluation (the training run's own, say), the first free RUN_DIR/eval-2, eval-3, ...: nothing
is replaced unless `--out` names it.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import os
import sys
import zlib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mjxnav import arena
from mjxnav.checkpoint import CheckpointError, Policy, atomic_write, atomic_write_json, device_info, load_policy, versions
from mjxnav.config import SCENARIOS, ArenaConfig

DEFAULT_SCENARIOS = ("random", "6x6", "9x9", "12x12", "open", "env1", "env2", "env3", "env4")


@struct.dataclass
class Rollout:
    """Trials of one scenario. N trials, T = episode_steps, B = LiDAR beams."""

    layouts: arena.Layout  # every leaf (N, ...)
    position: jax.Array  # (T, N, 3) m, vehicle position at the end of each step
    velocity: jax.Array  # (T, N, 3) m/s
    alive: jax.Array  # (T, N) bool, the step belongs to the trial's (first) episode
    ranges: jax.Array  # (T, B) m, LiDAR of trial 0 at the start of each step
    outcome: dict  # name -> (N,) per trial: the env's episode/* figures of its (first) episode,
    # plus max_speed_mps and ended (1.0 if the episode ended within episode_steps)


def layout_keys(scenario: str, trials: int, seed: int) -> jax.Array:
    """Keys of the evaluation layouts: a stream of `seed` and the scenario's name."""
    base = jax.random.fold_in(jax.random.PRNGKey(seed), zlib.crc32(scenario.encode()) & 0x7FFFFFFF)
    return jax.random.split(base, trials)


def scenario_layouts(scenario: str, trials: int, seed: int, arena_config, jitter_m: float = 0.0):
    """`trials` layouts of a scenario, start positions optionally jittered by +-jitter_m."""
    keys = layout_keys(scenario, trials, seed)
    layouts = jax.vmap(lambda k: arena.scenario(scenario, k, arena_config))(keys)
    if jitter_m > 0:
        noise = jax.random.uniform(jax.random.PRNGKey(seed + 1), (trials, 2), minval=-jitter_m,
                                   maxval=jitter_m)
        layouts = layouts.replace(start=layouts.start + noise)
    return layouts


@functools.lru_cache(maxsize=8)
def _rollout_fn(env, networks, deterministic: bool):
    steps = env.config.episode_steps
    beams = env.config.lidar.num_beams

    def run(params, layouts, key):
        n = layouts.start.shape[0]
        k_reset, k_act = jax.random.split(key)
        state = jax.vmap(env.reset_to)(layouts, jax.random.split(k_reset, n))
        names = [k for k in state.metrics if k.startswith("episode/")]

        def body(carry, step_key):
            state, recorded, result, max_speed = carry
            ranges0 = (state.obs[0, 4:4 + beams] + 1.0) * (env.config.lidar.range_m / 2)
            action = networks.act(params, state.obs, step_key, deterministic)
            state = jax.vmap(env.step)(state, action)
            alive = ~recorded
            first = (state.done > 0) & alive
            result = {k: jnp.where(first, state.metrics[k], result[k]) for k in names}
            speed = jnp.linalg.norm(state.info["final_velocity"][:, :2], axis=-1)
            max_speed = jnp.where(alive, jnp.maximum(max_speed, speed), max_speed)
            out = (state.info["final_position"], state.info["final_velocity"], alive, ranges0)
            return (state, recorded | first, result, max_speed), out

        zeros = jnp.zeros((n,), jnp.float32)
        init = (state, jnp.zeros((n,), bool), {k: zeros for k in names}, zeros)
        (_, recorded, result, max_speed), (pos, vel, alive, ranges) = jax.lax.scan(
            body, init, jax.random.split(k_act, steps))
        outcome = {k.removeprefix("episode/"): v for k, v in result.items()}
        outcome["max_speed_mps"] = max_speed
        outcome["ended"] = recorded.astype(jnp.float32)
        return Rollout(layouts=layouts, position=pos, velocity=vel, alive=alive, ranges=ranges,
                       outcome=outcome)

    return jax.jit(run)


def run_trials(policy: Policy, env, layouts, seed: int = 0, deterministic: bool = True) -> Rollout:
    """Fly one episode per layout (leading axis N) with the policy; see the module docstring."""
    fn = _rollout_fn(env, policy.networks, bool(deterministic))
    return fn(policy.params, layouts, jax.random.PRNGKey(seed))


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    center = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, center - half), min(1.0, center + half))


def summarize(outcome: dict, identical: bool = False) -> dict:
    """Scenario figures (see the module docstring) from a Rollout's per-trial outcome.

    `identical` says every trial flew the same flight (a fixed layout, mean actions, no noise):
    the rates are then those of one flight and the intervals those of a single trial.
    """
    o = {k: np.asarray(v, np.float64) for k, v in outcome.items()}
    n = len(o["success"])
    out: dict = {"trials": n, "distinct_trials": 1 if identical else n}
    for name in ("success", "collision", "timeout"):
        k = int(round(o[name].sum()))
        out[f"{name}_rate"] = k / n
        out[f"{name}_ci95"] = list(wilson_interval(int(round(o[name][0])), 1) if identical
                                   else wilson_interval(k, n))
    reached = o["reached"] > 0
    out["reached_rate"] = float(reached.mean())
    out["time_to_goal_s"] = float(o["time_to_goal_s"][reached].mean()) if reached.any() else None
    out["time_to_goal_s_std"] = float(o["time_to_goal_s"][reached].std()) if reached.any() else None
    out["path_length_m"] = float(o["path_length_m"].mean())
    out["mean_speed_mps"] = float(o["mean_speed_mps"].mean())
    out["max_speed_mps"] = float(o["max_speed_mps"].max())
    out["min_clearance_m"] = float(o["min_clearance_m"].mean())
    out["min_clearance_worst_m"] = float(o["min_clearance_m"].min())
    out["lidar_utilization"] = float(o["lidar_utilization"].mean())
    out["return"] = float(o["return"].mean())
    out["episode_length_s"] = float(o["length"].mean())
    return out


def evaluate(policy: Policy, scenarios=DEFAULT_SCENARIOS, trials: int = 100, seed: int = 0,
             deterministic: bool = True, jitter_m: float = 0.0, env=None, arena_config=None):
    """Summaries and rollouts of a policy on each scenario: ({name: summary}, {name: Rollout}).

    Without `env`, the policy flies in its own environment config except for the arena
    settings, which are `arena_config` (default: the standard `ArenaConfig()`), so policies
    trained with other arena settings (a smaller model capacity, say) meet the same layouts.
    """
    from mjxnav.env import NavEnv

    if env is None:
        env_config = dataclasses.replace(policy.env_config, arena_config=arena_config or ArenaConfig())
        env = NavEnv(env_config)
    summaries, rollouts = {}, {}
    for name in scenarios:
        layouts = scenario_layouts(name, trials, seed, env.config.arena_config, jitter_m)
        rollout = run_trials(policy, env, layouts, seed, deterministic)
        lidar_cfg = env.config.lidar
        identical = (name in arena.TABLE3 and deterministic and jitter_m == 0
                     and lidar_cfg.noise_std_m == 0 and lidar_cfg.dropout_prob == 0)
        summary = summarize(rollout.outcome, identical)
        summary["episode_length_s"] *= env.config.control_period_s
        summaries[name], rollouts[name] = summary, rollout
    return summaries, rollouts


def markdown_table(summaries: dict) -> str:
    """A markdown table of scenario summaries."""

    def pct(s, k):
        lo, hi = s[f"{k}_ci95"]
        return f"{100 * s[f'{k}_rate']:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}]"

    def num(v, fmt="{:.2f}"):
        return "-" if v is None else fmt.format(v)

    rows = ["| scenario | trials | success [95 % CI] | collision | timeout | time to goal s | "
            "path m | mean / max speed m/s | min clearance m | LiDAR util. |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, s in summaries.items():
        trials = str(s["trials"])
        if s.get("distinct_trials", s["trials"]) != s["trials"]:
            trials += f" ({s['distinct_trials']} distinct)"
        rows.append(
            f"| {name} | {trials} | {pct(s, 'success')} | {pct(s, 'collision')} | "
            f"{pct(s, 'timeout')} | {num(s['time_to_goal_s'])} | {num(s['path_length_m'])} | "
            f"{s['mean_speed_mps']:.2f} / {s['max_speed_mps']:.2f} | {s['min_clearance_m']:.2f} | "
            f"{100 * s['lidar_utilization']:.0f} % |")
    return "\n".join(rows)


def write_results(out_dir: str | Path, summaries: dict, policy: Policy, trials: int, seed: int,
                  deterministic: bool, extra: dict | None = None) -> dict:
    """Write results.json and results.md into out_dir; return the JSON document."""
    doc = {
        "scenarios": summaries,
        "policy": policy.source,
        "trials": trials,
        "seed": seed,
        "deterministic": deterministic,
        "versions": versions(),
        "device": device_info(),
        **(extra or {}),
    }
    out_dir = Path(out_dir)
    atomic_write_json(out_dir / "results.json", doc)
    atomic_write(out_dir / "results.md", (markdown_table(summaries) + "\n").encode())
    return doc


# ------------------------------------------------------------------------------------ CLI


def _parse(argv):
    p = argparse.ArgumentParser(prog="python -m mjxnav.evaluate", description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", required=True, help="run directory, policy.json/policy.npz or checkpoint")
    p.add_argument("--scenarios", default=",".join(DEFAULT_SCENARIOS),
                   help="comma-separated scenario names (default: all)")
    p.add_argument("--trials", type=int, default=100, help="trials per scenario (default 100)")
    p.add_argument("--seed", type=int, default=0, help="seed of the evaluation layouts and noise")
    p.add_argument("--out", default=None, help="output folder (default: POLICY_RUN_DIR/eval, or "
                   "eval-2, eval-3, ... beside it when eval/ already holds results)")
    p.add_argument("--stochastic", action="store_true", help="sample actions instead of the mean")
    p.add_argument("--jitter-m", type=float, default=0.0, help="jitter start positions by +- this")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    args = p.parse_args(argv)
    scenarios = tuple(s.strip() for s in args.scenarios.split(",") if s.strip())
    bad = [s for s in scenarios if s not in SCENARIOS]
    if bad or not scenarios:
        raise ValueError(f"--scenarios must list names from {', '.join(SCENARIOS)} (got {args.scenarios!r})")
    if args.trials < 1:
        raise ValueError(f"--trials must be >= 1 (got {args.trials})")
    if not (args.jitter_m >= 0 and math.isfinite(args.jitter_m)):
        raise ValueError(f"--jitter-m must be a finite number >= 0 (got {args.jitter_m})")
    return args, scenarios


def _default_out(run_dir: Path) -> Path:
    """RUN_DIR/eval, or the first of eval-2, eval-3, ... when it already holds results."""
    for i in range(1, 10_000):
        out = run_dir / ("eval" if i == 1 else f"eval-{i}")
        if not (out / "results.json").exists():
            if i > 1:
                print(f"{run_dir / 'eval'} holds an earlier evaluation: writing {out} beside it "
                      "(--out to choose)", file=sys.stderr)
            return out
    raise ValueError(f"{run_dir} holds too many evaluations: pass --out")


def _check_writable(out: Path) -> None:
    """Create out and write a probe file in it: an unwritable output shows before the evaluation."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write_test.{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise OSError(f"output folder {out} is not writable: {e.strerror or e}") from None


def main(argv=None) -> int:
    try:
        args, scenarios = _parse(argv)
        policy = load_policy(args.policy)
        if policy.note:
            print(policy.note, file=sys.stderr)
        source = Path(args.policy)
        out = Path(args.out) if args.out else _default_out(source if source.is_dir() else source.parent)
        _check_writable(out)
    except (ValueError, CheckpointError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    deterministic = not args.stochastic
    summaries, rollouts = evaluate(policy, scenarios, args.trials, args.seed, deterministic, args.jitter_m)
    try:
        write_results(out, summaries, policy, args.trials, args.seed, deterministic,
                      {"jitter_m": args.jitter_m})
        if not args.no_figures:
            from mjxnav import plots

            for name, rollout in rollouts.items():
                plots.evaluation_figures(rollout, name, out, policy.env_config)
    except OSError as e:
        print(f"error: cannot write the results to {out}: {e.strerror or e}", file=sys.stderr)
        return 2
    print(markdown_table(summaries))
    print(f"wrote {out / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
