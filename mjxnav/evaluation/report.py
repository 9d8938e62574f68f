"""Summaries of trials per scenario, their markdown tables and results.json, and `evaluate`:
flights on held-out layouts of several scenarios, summarized."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from mjxnav import scenarios as registry
from mjxnav.config import (
    ArenaConfig,
    EnvConfig,
)
from mjxnav.evaluation.outcomes import FAILURE_CLASSES, UNSEEN_NOTE
from mjxnav.evaluation.stats import wilson_interval
from mjxnav.evaluation.trials import run_trials, scenario_layouts
from mjxnav.learn.checkpoint import (
    atomic_write,
    atomic_write_json,
    device_info,
    versions,
)
from mjxnav.task.env import NavEnv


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
    if "max_heading_drift_deg" in o:  # per trial, its largest heading drift (heading_drift_deg)
        drift = o["max_heading_drift_deg"]
        out["heading_drift_deg"] = float(drift.mean())
        out["heading_drift_p90_deg"] = float(np.percentile(drift, 90))
        out["heading_drift_max_deg"] = float(drift.max())
    out["return"] = float(o["return"].mean())
    out["episode_length_s"] = float(o["length"].mean())
    if "failure_class" in o:
        # Shares of all trials, so that they add up to the failure rate 1 - success_rate.
        classes = o["failure_class"].astype(int)
        for i, name in enumerate(FAILURE_CLASSES):
            hit = classes == i
            k = int(hit.sum())
            out[f"failure/{name}_rate"] = k / n
            out[f"failure/{name}_ci95"] = list(wilson_interval(int(hit[0]), 1) if identical
                                               else wilson_interval(k, n))
    if "collision_unseen" in o:
        # A share of all trials, as the classes are (the failure table adds its share of the
        # collisions).
        unseen = o["collision_unseen"] > 0
        k = int(unseen.sum())
        out["collision_unseen_rate"] = k / n
        out["collision_unseen_ci95"] = list(wilson_interval(int(unseen[0]), 1) if identical
                                            else wilson_interval(k, n))
    return out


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
    failures = failure_table(summaries)
    return "\n".join(rows) + ("\n\n" + failures if failures else "")


def failure_table(summaries: dict) -> str:
    """A markdown table of the failure classes (shares of all trials, 95 % CI), one column per
    class that occurs in some scenario; "" when no summary has failure classes or none failed."""

    def pct(s, k):
        lo, hi = s[f"failure/{k}_ci95"]
        return f"{100 * s[f'failure/{k}_rate']:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]"

    with_classes = {n: s for n, s in summaries.items() if "failure/collision_wall_rate" in s}
    present = [c for c in FAILURE_CLASSES
               if any(s[f"failure/{c}_rate"] > 0 for s in with_classes.values())]
    if not present:
        return ""
    rows = ["| scenario | failed | " + " | ".join(c.replace("_", " ") for c in present) + " |",
            "| --- | --- | " + " | ".join("---" for _ in present) + " |"]
    for name, s in with_classes.items():
        cells = " | ".join(pct(s, c) for c in present)
        rows.append(f"| {name} | {100 * (1 - s['success_rate']):.1f} % | {cells} |")
    absent = [c for c in FAILURE_CLASSES if c not in present]
    note = (f"\n\nFailure classes as shares of all trials; none in any scenario: "
            f"{', '.join(absent)}." if absent else "\n\nFailure classes as shares of all trials.")
    unseen = [f"{name} {100 * s['collision_unseen_rate']:.1f} % "
              f"[{100 * s['collision_unseen_ci95'][0]:.1f}, {100 * s['collision_unseen_ci95'][1]:.1f}]"
              f" of all trials ({_share(s['collision_unseen_rate'], s['collision_rate'])} of its "
              f"collisions)" for name, s in with_classes.items() if "collision_unseen_rate" in s]
    if unseen:
        note += f" Unseen collisions: {'; '.join(unseen)}. {UNSEEN_NOTE}"
    return "\n".join(rows) + note


def _share(part: float, whole: float) -> str:
    return f"{100 * part / whole:.0f} %" if whole > 0 else "none"


def write_results(out_dir: str | Path, summaries: dict, policy, trials: int, seed: int,
                  deterministic: bool, extra: dict | None = None) -> dict:
    """Write results.json and results.md into out_dir; return the JSON document. `policy` is a
    `Policy` or anything with a `source` string (a planner)."""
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
    atomic_write(out_dir / "results.md", (markdown_table(summaries) + "\n").encode())
    atomic_write_json(out_dir / "results.json", doc)  # last: it marks a finished evaluation
    return doc


def evaluate(policy, scenarios=None, trials: int = 100, seed: int = 0,
             deterministic: bool = True, jitter_m: float = 0.0, env=None, arena_config=None):
    """Summaries and rollouts of a policy on each scenario: ({name: summary}, {name: Rollout}).

    `scenarios` defaults to the registry's default list (`mjxnav.scenarios.default_names()`, asked
    at the call).

    `policy` is a `Policy` or an `Actor` (a planner of `mjxnav.evaluation.planners`, say). Without `env`,
    it flies in its own environment config (a Policy's `env_config`, an Actor's `env_config`
    attribute, else `EnvConfig()`) except for the arena settings (`EnvConfig.arena`), which are
    `arena_config` (default: the standard `ArenaConfig()`), so policies trained with other arena
    settings (a smaller model capacity, say) meet the same layouts.
    """

    if env is None:
        own = getattr(policy, "env_config", None) or EnvConfig()
        env_config = dataclasses.replace(own, arena=arena_config or ArenaConfig())
        env = NavEnv(env_config)
    summaries, rollouts = {}, {}
    for name in registry.default_names() if scenarios is None else scenarios:
        layouts = scenario_layouts(name, trials, seed, env.config.arena, jitter_m)
        rollout = run_trials(policy, env, layouts, seed, deterministic)
        lidar_cfg = env.config.lidar
        identical = (registry.get(name).fixed and deterministic and jitter_m == 0
                     and lidar_cfg.noise_std_m == 0 and lidar_cfg.dropout_prob == 0
                     and not env.config.randomization.enabled)
        summary = summarize(rollout.outcome, identical)
        summary["episode_length_s"] *= env.config.control_period_s
        summaries[name], rollouts[name] = summary, rollout
    return summaries, rollouts
