"""The paper's final experiment (Sections 4.2-4.3, Table 3, Figures 10-14).

    python -m experiments.randomized_policy --budget small
    python -m experiments.randomized_policy --budget full --seeds 0,1,2
    python -m experiments.randomized_policy --policies runs/gpu-random   # evaluate a trained one

One policy (per seed) is trained in the randomized environment (Figure 10: enclosure sides,
interior wall, gap, start, goal and 0-4 cylinders drawn per episode) and evaluated, policy mean:

- on Table 3's env1..env4 exactly as printed (one flight each: the layouts are fixed and the
  policy deterministic), as the paper's real flights (Figures 12-14);
- on the same layouts with the start jittered by up to +-`--jitter-m` (default 0.3 m) in x and y,
  100 trials each, for a rate with an interval;
- on 100 held-out random layouts (evaluation seed disjoint from the training draws).

The paper: the same policy reached and hovered at the goal in all four Table 3 layouts.
Writes results.json, results.md, table3_trajectories.png (Figure 14), table3_position.png
(Figure 12), table3_velocity.png (Figure 13), random_trajectories.png, training.png and
paths.npz under experiments/results/randomized_policy/; policies go to OUT/runs/.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from experiments import common

NAME = "randomized_policy"
TABLE3 = ("env1", "env2", "env3", "env4")
EVAL_SEED = 2026
DEFAULT_JITTER_M = 0.3


def run(budget_name: str = "small", seeds=(0, 1, 2), out_dir: str | Path | None = None,
        runs_dir: str | Path | None = None, trials: int | None = None,
        jitter_m: float = DEFAULT_JITTER_M, figures: bool = True,
        policies_dir: str | Path | None = None, random_trials: int | None = None,
        backend: str | None = None) -> dict:
    """Train in the randomized environment (or load `policies_dir`'s `random-seed<s>/`
    policies, or the one policy folder it is), evaluate (see the module docstring); returns
    the JSON document."""
    budget = common.get_budget(budget_name, backend)
    trials = trials or budget.config().eval_trials
    random_trials = random_trials or trials
    out = Path(out_dir) if out_dir else common.RESULTS_DIR / NAME
    runs = Path(runs_dir) if runs_dir else out / "runs"
    t_start = time.time()
    config = common.train_config(budget, "random", seeds[0])
    sweep, loaded = common.train_or_load(config, seeds, runs, policies_dir, budget.name)
    seeds, config = sweep.seeds, sweep.config
    record = common.run_record(budget, seeds)
    if loaded:
        record["policies_loaded_from"] = str(policies_dir)
    env = common.evaluation_env(sweep.config.env)
    t_eval = time.time()
    exact, exact_rollouts = common.evaluate_sweep(sweep, TABLE3, 1, EVAL_SEED, env,
                                                  keep_rollouts=len(sweep.policies))
    jittered, _ = common.evaluate_sweep(sweep, TABLE3, trials, EVAL_SEED, env, jitter_m=jitter_m)
    held_out, random_rollouts = common.evaluate_sweep(sweep, ("random",), random_trials, EVAL_SEED, env)
    eval_s = time.time() - t_eval
    results = {
        "table3_exact": {name: {"outcome_seeds": [_outcome(d[name]) for d in exact],
                                "per_seed": [d[name] for d in exact]} for name in TABLE3},
        "table3_jittered": {name: {**common.aggregate([d[name] for d in jittered]),
                                   "per_seed": [d[name] for d in jittered]} for name in TABLE3},
        "random": {**common.aggregate([d["random"] for d in held_out]),
                   "per_seed": [d["random"] for d in held_out]},
    }
    doc = {
        "experiment": NAME,
        **record,
        "trials": trials,
        "random_trials": random_trials,
        "jitter_m": jitter_m,
        "eval_seed": EVAL_SEED,
        "paper": {"table3": "the same policy avoided the obstacles and hovered at the goal in all "
                            "four layouts (real flights, Figures 12-14)",
                  "source": "the paper (docs/sources.md), Section 4.3"},
        "training": {"config": common.config_record(config), "env_steps_per_seed": sweep.env_steps,
                     "train_wall_s": sweep.train_s, "compile_s": sweep.compile_s, "eval_wall_s": eval_s,
                     "nan_seeds": sweep.nan_seeds, "history": sweep.history,
                     "policies": [p.source for p in sweep.policies],
                     **({"trained_by": sweep.trained_by} if sweep.trained_by else {})},
        "results": results,
        "wall_s": time.time() - t_start,
    }
    markdown = tables(doc)
    common.write_outputs(out, doc, markdown)
    if figures:
        # One trial per seed: the seeds' flights side by side in each layout.
        table3 = {name: common.stack_trials(rolls) for name, rolls in exact_rollouts.items()}
        write_figures(doc, table3, random_rollouts["random"][0], out, env.config)
        common.save_paths(out / "paths.npz", {**table3, "random": random_rollouts["random"][0]})
    common.log(f"wrote {out} ({doc['wall_s'] / 60:.1f} min)")
    print(markdown)
    return doc


def _outcome(summary: dict) -> str:
    if summary["success_rate"] > 0:
        return "success"
    return "collision" if summary["collision_rate"] > 0 else "timeout"


def tables(doc: dict) -> str:
    res = doc["results"]
    b = doc["budget"]
    seeds = doc["seeds"]
    lines = [f"# One policy trained in the randomized environment ({b['name']} budget)", ""]
    if "policies_loaded_from" in doc:
        lines += [f"Policies loaded from `{doc['policies_loaded_from']}`, seeds "
                  f"{', '.join(map(str, seeds))}; policy mean.", ""]
    else:
        lines += [f"Trained with {b['total_timesteps']:,} steps per seed ({b['num_envs']} envs, "
                  f"{b['backend']} backend), seeds {', '.join(map(str, seeds))}; policy mean.", ""]
    if b["name"] != "full" and "policies_loaded_from" not in doc:
        lines += [f"**The {b['name']} budget is {b['total_timesteps'] / 2e8:.2%} of the paper's 2e8 "
                  "steps: the policy is barely trained; this is not a reproduction of the paper's "
                  "result.**", ""]
    lines += ["## Table 3 layouts as printed (one flight per seed; paper: all four solved)", "",
              "| layout | outcome per seed | time to goal s | path m | max speed m/s | min clearance m |",
              "| --- | --- | --- | --- | --- | --- |"]
    best = best_seed(doc)
    for name, e in res["table3_exact"].items():
        s = e["per_seed"][best]
        ttg = "-" if s["time_to_goal_s"] is None else f"{s['time_to_goal_s']:.2f}"
        lines.append(f"| {name} | {', '.join(e['outcome_seeds'])} | {ttg} | {s['path_length_m']:.2f} | "
                     f"{s['max_speed_mps']:.2f} | {s['min_clearance_m']:.2f} |")
    lines += ["", f"(outcomes of seeds {', '.join(map(str, seeds))}; time, path, speed and clearance "
              f"of seed {seeds[best]}, the seed with the most Table 3 successes)", "",
              f"## Table 3 layouts, start jittered by up to +-{doc['jitter_m']} m ({doc['trials']} trials per seed)",
              "", "| layout | success [95 % CI] | per seed | reached | collision | timeout | LiDAR util. |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
    rows = list(res["table3_jittered"].items()) + [("random (held out)", res["random"])]
    for name, s in rows:
        if name.startswith("random"):
            lines += ["", f"## Held-out random layouts ({doc.get('random_trials', doc['trials'])} trials per seed)", "",
                      "| layouts | success [95 % CI] | per seed | reached | collision | timeout | LiDAR util. |",
                      "| --- | --- | --- | --- | --- | --- | --- |"]
        lines.append(f"| {name} | {common.pct(s['success_rate'], s['success_ci95'])} | "
                     f"{', '.join(f'{100 * v:.0f}' for v in s['success_rate_seeds'])} | "
                     f"{common.pct(s['reached_rate'])} | {common.pct(s['collision_rate'])} | "
                     f"{common.pct(s['timeout_rate'])} | {common.pct(s['lidar_utilization'])} |")
    t = doc["training"]
    m = doc["machine"]
    where = ""
    if t.get("trained_by"):
        dev = t["trained_by"].get("device") or {}
        where = f" on {dev.get('backend', '?')} ({dev.get('device_kind', '?')}), by `{t['trained_by']['folder']}`"
    lines += ["", f"Training {t['train_wall_s']:.0f} s (compile {t['compile_s']:.0f} s){where}; evaluation "
              f"{t['eval_wall_s']:.0f} s, total {doc['wall_s'] / 60:.1f} min on {m['backend']} "
              f"({m['device_kind']}, {m['cpu_count']} CPUs)."]
    return "\n".join(lines)


def best_seed(doc: dict) -> int:
    """Index of the seed with the most successes on the exact Table 3 layouts (first on ties)."""
    exact = doc["results"]["table3_exact"].values()
    wins = [sum(e["outcome_seeds"][i] == "success" for e in exact) for i in range(len(doc["seeds"]))]
    return int(np.argmax(wins))


def write_figures(doc: dict, table3: dict, random_rollout, out: Path, env_config) -> list[Path]:
    """table3_trajectories.png (every seed's flight), table3_position / _velocity.png (the best
    seed's), random_trajectories.png and training.png."""
    from mjxnav.viz import plots

    r, dt = env_config.goal_radius_m, env_config.control_period_s
    best = best_seed(doc)
    budget = doc["budget"]["name"]
    paths = []
    for kind in ("trajectories", "position", "velocity"):
        fig = plots.scenarios_figure(table3, kind, trial=best, goal_radius_m=r, control_period_s=dt)
        who = (f"seeds {', '.join(map(str, doc['seeds']))}" if kind == "trajectories"
               else f"seed {doc['seeds'][best]}")
        fig.suptitle(f"Table 3 layouts, {who} ({budget} budget)", fontsize=10)
        paths.append(plots.save(fig, out / f"table3_{kind}.png", dpi=80))
    paths.append(plots.save(plots.trajectories_figure(random_rollout, "held-out random layouts", r, 8),
                            out / "random_trajectories.png", dpi=80))
    hist = doc["training"]["history"]
    if not hist:  # loaded policies: no training curves
        return paths
    series = {"success": np.asarray(hist["episode/success"], float),
              "reached": np.asarray(hist["episode/reached"], float),
              "collision": np.asarray(hist["episode/collision"], float)}
    fig = plots.new_figure(6.0, 3.5)
    ax = fig.add_subplot()
    steps = np.asarray(hist["env_steps"]) / 1e6
    for name, v in series.items():
        ax.plot(steps, 100 * v.mean(axis=1), label=name)
    ax.set_xlabel("environment steps per seed (M)")
    ax.set_ylabel("training episodes (%)")
    ax.legend(fontsize=8)
    ax.set_title("training in the randomized environment", fontsize=9)
    paths.append(plots.save(fig, out / "training.png"))
    return paths


def main(argv=None) -> int:
    p = common.experiment_parser(NAME, __doc__)
    p.add_argument("--jitter-m", type=float, default=DEFAULT_JITTER_M)
    p.add_argument("--policies", default=None,
                   help="evaluate these policies instead of training: a policy folder, or a "
                        "folder of random-seed<s>/ policies, or a finished mjxnav.sweep folder "
                        "of seeds")
    p.add_argument("--random-trials", type=int, default=None,
                   help="held-out random layouts per policy (default: --trials)")
    args = p.parse_args(argv)
    try:
        seeds = common.check_common_args(args)
        if args.jitter_m < 0:
            raise ValueError(f"--jitter-m must be >= 0 (got {args.jitter_m})")
        if args.policies and not Path(args.policies).is_dir():
            raise ValueError(f"--policies: no such folder {args.policies}")
        if args.random_trials is not None and args.random_trials < 1:
            raise ValueError(f"--random-trials must be >= 1 (got {args.random_trials})")
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    run(args.budget, seeds, args.out, args.runs, args.trials, args.jitter_m,
        policies_dir=args.policies, random_trials=args.random_trials, backend=args.backend)
    return 0


if __name__ == "__main__":
    sys.exit(main())
