"""The paper's wall-size ablation (Section 4.2, Figure 7).

    python -m experiments.wall_size_ablation --budget small            # CPU
    python -m experiments.wall_size_ablation --budget full --seeds 0,1,2,3,4   # GPU
    python -m experiments.wall_size_ablation --budget full --backend rigid --policies runs/wsa \
        --random-trials 1000       # evaluate policies trained as one mjxnav.sweep per arena

The last form is how the paper's budget ran here: each arena's seeds trained on the GPU as a
resumable `python -m mjxnav.sweep --preset gpu --seeds 0,1,2 --env.scenario ARENA --out
runs/wsa/ARENA` (which continues bit for bit with `--resume` after a call's time limit), and
this command evaluates them on any machine, carrying each sweep's curves, timing and device
into results.json (experiments/README.md has the whole sequence).

One policy per seed is trained in each of the 6x6, 9x9, 12x12 and open arenas, with the same
budget and the same seeds (`experiments.common`: one vmapped program per arena). Each policy
flies 100 held-out trials of the randomized environment (Figure 10) and of every training arena,
with the policy mean. The paper: 65 / 33 / 11 % success in the randomized environment for the
6x6 / 9x9 / 12x12 policies, and an open-arena policy that reaches the goal in the open arena but
fails in every enclosed one.

Success is `mjxnav.evaluate`'s: the goal radius was reached and the vehicle is inside it when the
episode times out (it "reaches and hovers", as the paper's real flights do). "Reached" (the goal
radius entered at least once) is reported beside it.

Writes under `--out` (default experiments/results/wall_size_ablation/): results.json (budget,
seeds, machine, versions, training configs, per-seed and pooled figures), results.md (the
tables), success.png, transfer.png, training.png, trajectories_<arena>.png, paths.npz (a few
flown paths per policy for the notebook). Trained policies go to `--runs`
(default OUT/runs/, meant to stay out of git).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from experiments import common

NAME = "wall_size_ablation"
TRAIN_ARENAS = ("6x6", "9x9", "12x12", "open")
EVAL_SCENARIOS = ("random", "6x6", "9x9", "12x12", "open")
PAPER_RANDOM_SUCCESS = {"6x6": 0.65, "9x9": 0.33, "12x12": 0.11, "open": 0.0}
"""Success in the randomized environment, Section 4.2; the open policy "failed" indoors."""
EVAL_SEED = 2024
"""Seed of the held-out evaluation layouts (training draws come from the training seeds)."""


def run(budget_name: str = "small", seeds=(0, 1, 2), out_dir: str | Path | None = None,
        runs_dir: str | Path | None = None, arenas=TRAIN_ARENAS, trials: int | None = None,
        figures: bool = True, policies_dir: str | Path | None = None,
        random_trials: int | None = None, backend: str | None = None) -> dict:
    """Train (or load `policies_dir`'s policies, `common.load_policies`), evaluate and write the
    ablation (see the module docstring); returns results.json. `random_trials` (default
    `trials`) sets the held-out random layouts per policy apart from the arenas' trials."""
    budget = common.get_budget(budget_name, backend)
    trials = trials or budget.config().eval_trials
    random_trials = random_trials or trials
    out = Path(out_dir) if out_dir else common.RESULTS_DIR / NAME
    runs = Path(runs_dir) if runs_dir else out / "runs"
    record = common.run_record(budget, seeds)
    if policies_dir:
        record["policies_loaded_from"] = str(policies_dir)
    t_start = time.time()
    results: dict = {}
    training: dict = {}
    rollouts_by_arena: dict = {}
    eval_env = None
    for arena in arenas:
        config = common.train_config(budget, arena, seeds[0])
        sweep, _ = common.train_or_load(config, seeds, runs, policies_dir, budget.name)
        config = sweep.config
        if eval_env is None:
            eval_env = common.evaluation_env(config.env)
        t_eval = time.time()
        others = tuple(name for name in EVAL_SCENARIOS if name != "random")
        per_seed, rollouts = common.evaluate_sweep(sweep, others, trials, EVAL_SEED, eval_env)
        per_random, rollouts_random = common.evaluate_sweep(sweep, ("random",), random_trials,
                                                            EVAL_SEED, eval_env)
        for d, r in zip(per_seed, per_random):
            d.update(r)
        rollouts.update(rollouts_random)
        eval_s = time.time() - t_eval
        results[arena] = {
            name: {**common.aggregate([d[name] for d in per_seed]),
                   "per_seed": [d[name] for d in per_seed]}
            for name in EVAL_SCENARIOS
        }
        training[arena] = {
            "config": common.config_record(config),
            "env_steps_per_seed": sweep.env_steps,
            "train_wall_s": sweep.train_s,
            "compile_s": sweep.compile_s,
            "eval_wall_s": eval_s,
            "nan_seeds": sweep.nan_seeds,
            "history": sweep.history,
            "policies": [p.source for p in sweep.policies],
            **({"trained_by": sweep.trained_by} if sweep.trained_by else {}),
        }
        rollouts_by_arena[arena] = {name: rolls[0] for name, rolls in rollouts.items()}
        s = results[arena]["random"]
        common.log(f"{arena}: random-env success {common.pct(s['success_rate'], s['success_ci95'])}, "
                   f"reached {common.pct(s['reached_rate'])} ({eval_s:.0f} s)")
    doc = {
        "experiment": NAME,
        **record,
        "trials": trials,
        "random_trials": random_trials,
        "eval_seed": EVAL_SEED,
        "train_arenas": list(arenas),
        "eval_scenarios": list(EVAL_SCENARIOS),
        "paper": {"random_success": PAPER_RANDOM_SUCCESS,
                  "open_policy": "reaches the goal in the open arena, fails in every enclosed one",
                  "source": "the paper (docs/sources.md), Section 4.2"},
        "results": results,
        "training": training,
        "wall_s": time.time() - t_start,
    }
    markdown = tables(doc)
    common.write_outputs(out, doc, markdown)
    if figures:
        write_figures(doc, rollouts_by_arena, out, eval_env.config if eval_env else None)
        common.save_paths(out / "paths.npz", {f"{a}/{s}": r for a, rolls in rollouts_by_arena.items()
                                              for s, r in rolls.items() if s in ("random", a)})
    common.log(f"wrote {out} ({doc['wall_s'] / 60:.1f} min)")
    print(markdown)
    return doc


def ordered(doc: dict) -> dict:
    """doc["results"] in training-arena order (results.json stores its keys sorted)."""
    res = doc["results"]
    return {a: res[a] for a in doc.get("train_arenas", TRAIN_ARENAS) if a in res}


def tables(doc: dict) -> str:
    """The markdown of results.md: the headline table beside the paper's, the transfer matrix."""
    res = ordered(doc)
    budget = doc["budget"]
    seeds = doc["seeds"]
    n = doc["trials"]
    lines = [
        f"# Wall-size ablation ({budget['name']} budget)",
        "",
        f"Policies trained in each arena with {budget['total_timesteps']:,} steps per seed "
        f"({budget['num_envs']} envs, {budget['backend']} backend), seeds {', '.join(map(str, seeds))}; "
        f"{n} held-out trials per seed and scenario (evaluation seed {doc['eval_seed']}), policy mean. "
        f"Rates are the mean over seeds with the 95 % Wilson interval of the pooled "
        f"{len(seeds)} x {n} trials in brackets; per-seed rates in their own column.",
        "",
    ]
    if budget["name"] != "full":
        lines += [f"**The {budget['name']} budget is {budget['total_timesteps'] / 2e8:.2%} of the "
                  "paper's 2e8 steps per policy: these policies are barely trained, and the "
                  "numbers below are not a reproduction of the paper's.**", ""]
    lines += ["## Success in the randomized environment (paper: Section 4.2)", "",
              "| trained in | success (ours) | per seed | reached (ours) | collision | LiDAR util. in training arena | paper |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
    for arena, by_scenario in res.items():
        s = by_scenario["random"]
        own = by_scenario.get(arena, s)
        paper = doc["paper"]["random_success"].get(arena)
        paper_text = ("fails indoors" if arena == "open" else f"{100 * paper:.0f} %") if paper is not None else "-"
        lines.append(
            f"| {arena} | {common.pct(s['success_rate'], s['success_ci95'])} | "
            f"{', '.join(f'{100 * v:.0f}' for v in s['success_rate_seeds'])} | "
            f"{common.pct(s['reached_rate'], s['reached_ci95'])} | {common.pct(s['collision_rate'])} | "
            f"{common.pct(own['lidar_utilization'])} | {paper_text} |")
    lines += ["", "## Success in every arena (rows: trained in; columns: evaluated in)", "",
              "| trained in | " + " | ".join(doc["eval_scenarios"]) + " |",
              "| --- | " + " | ".join("---" for _ in doc["eval_scenarios"]) + " |"]
    for arena, by_scenario in res.items():
        cells = [common.pct(by_scenario[s]["success_rate"], by_scenario[s]["success_ci95"])
                 for s in doc["eval_scenarios"]]
        lines.append(f"| {arena} | " + " | ".join(cells) + " |")
    lines += ["", "Reached (goal radius entered at least once):", "",
              "| trained in | " + " | ".join(doc["eval_scenarios"]) + " |",
              "| --- | " + " | ".join("---" for _ in doc["eval_scenarios"]) + " |"]
    for arena, by_scenario in res.items():
        cells = [common.pct(by_scenario[s]["reached_rate"]) for s in doc["eval_scenarios"]]
        lines.append(f"| {arena} | " + " | ".join(cells) + " |")
    lines += ["", "## Cost", "", "| arena | steps per seed | train wall s (compile) | trained on | eval wall s |",
              "| --- | --- | --- | --- | --- |"]
    m = doc["machine"]
    for arena in [a for a in doc.get("train_arenas", TRAIN_ARENAS) if a in doc["training"]]:
        t = doc["training"][arena]
        dev = (t.get("trained_by") or {}).get("device") or m
        lines.append(f"| {arena} | {t['env_steps_per_seed']:,} | {t['train_wall_s']:.0f} ({t['compile_s']:.0f}) | "
                     f"{dev.get('device_kind', '?')} | {t['eval_wall_s']:.0f} |")
    lines += ["", f"Evaluation machine: {m['backend']} ({m['device_kind']}, {m['cpu_count']} CPUs), "
              f"jax {doc['versions'].get('jax')}, mujoco {doc['versions'].get('mujoco')}; "
              f"total {doc['wall_s'] / 60:.1f} min."]
    return "\n".join(lines)


def write_figures(doc: dict, rollouts_by_arena: dict, out: Path, env_config) -> list[Path]:
    """success.png (ours beside the paper), transfer.png, training.png, trajectories_<arena>.png."""
    from mjxnav.viz import plots

    res = ordered(doc)
    arenas = list(res)
    paths = []
    s = [res[a]["random"] for a in arenas]
    paper = [100 * doc["paper"]["random_success"][a] if a in doc["paper"]["random_success"] else None
             for a in arenas]
    fig = plots.comparison_figure(
        arenas, [100 * x["success_rate"] for x in s], [[100 * v for v in x["success_ci95"]] for x in s],
        paper, ylabel="success in the randomized env. (%)",
        title=f"Wall-size ablation, {doc['budget']['name']} budget, seeds {doc['seeds']}",
        per_seed=[[100 * v for v in x["success_rate_seeds"]] for x in s])
    paths.append(plots.save(fig, out / "success.png"))
    grid = [[res[a][sc]["success_rate"] for sc in doc["eval_scenarios"]] for a in arenas]
    paths.append(plots.save(plots.heatmap_figure(arenas, doc["eval_scenarios"], grid,
                                                 title="success (mean over seeds)"),
                            out / "transfer.png"))
    fig = plots.new_figure(6.5, 3.8)
    ax = fig.add_subplot()
    for k, arena in enumerate(arenas):
        hist = doc["training"][arena]["history"]
        steps = np.asarray(hist["env_steps"]) / 1e6
        for key, style in (("episode/success", "-"), ("episode/reached", ":")):
            v = 100 * np.asarray(hist[key], float).mean(axis=1)
            ax.plot(steps, v, style, color=f"C{k}", label=f"{arena} {key.split('/')[1]}")
    ax.set_xlabel("environment steps per seed (M)")
    ax.set_ylabel("training episodes (%)")
    ax.set_title("training: success (solid) and reached (dotted), mean over seeds", fontsize=9)
    ax.legend(fontsize=6, ncol=2)
    paths.append(plots.save(fig, out / "training.png"))
    goal_radius = env_config.goal_radius_m if env_config else 1.0
    for arena, rolls in rollouts_by_arena.items():
        fig = plots.trajectories_figure(rolls["random"], f"{arena} policy (seed {doc['seeds'][0]}) in random",
                                        goal_radius, max_panels=8)
        paths.append(plots.save(fig, out / f"trajectories_{arena}.png", dpi=80))
    return paths


def main(argv=None) -> int:
    p = common.experiment_parser(NAME, __doc__)
    p.add_argument("--arenas", default=",".join(TRAIN_ARENAS), help="training arenas")
    p.add_argument("--policies", default=None,
                   help="evaluate these policies instead of training: a folder holding, per arena, "
                        "a finished mjxnav.sweep folder <arena>/ or policy folders <arena>-seed<s>/")
    p.add_argument("--random-trials", type=int, default=None,
                   help="held-out random layouts per policy (default: --trials)")
    args = p.parse_args(argv)
    try:
        seeds = common.check_common_args(args)
        if args.policies and not Path(args.policies).is_dir():
            raise ValueError(f"--policies: no such folder {args.policies}")
        if args.random_trials is not None and args.random_trials < 1:
            raise ValueError(f"--random-trials must be >= 1 (got {args.random_trials})")
        arenas = tuple(a.strip() for a in args.arenas.split(",") if a.strip())
        bad = [a for a in arenas if a not in TRAIN_ARENAS]
        if bad or not arenas:
            raise ValueError(f"--arenas must list names from {', '.join(TRAIN_ARENAS)} (got {args.arenas!r})")
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    run(args.budget, seeds, args.out, args.runs, arenas, args.trials, policies_dir=args.policies,
        random_trials=args.random_trials, backend=args.backend)
    return 0


if __name__ == "__main__":
    sys.exit(main())
