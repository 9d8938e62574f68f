"""LiDAR "effective utilization" per arena (the paper's Figure 8).

    python -m experiments.lidar_utilization --budget small
    python -m experiments.lidar_utilization --policies experiments/results/wall_size_ablation/runs

Utilization is the share of the 417 beams that return within the 5 m range
(`mjxnav.sim.lidar.utilization`). The paper reports about 100 % in 6x6, 70-90 % in 9x9 and about
50 % in 12x12. It is measured here three ways, reported separately:

1. **reference** flights, independent of any policy: a scripted flight from the start to a
   point 0.8 m before the gap's middle, through the gap, then straight to the goal at up to
   1.5 m/s (`scripted_action`), through the same environment (controller, physics, LiDAR);
   the arena's start and goal are drawn at random per trial, as in training;
2. **policy** flights: the policy trained in that arena (`--policies DIR` with
   `<arena>-seed<s>/` policies, e.g. the wall-size ablation's runs, or a finished
   `mjxnav.sweep` folder `<arena>/` per arena; otherwise one policy per arena is trained here
   on `--budget`), flying held-out trials of its own arena, policy mean;
3. **training**: `episode/lidar_utilization` of the training episodes themselves (the
   stochastic policy, all of training), the closest to what the paper's Figure 8 shows; with
   `--policies`, read from the sweep's curves.json or the wall-size ablation's results.json.

For 1 and 2 the statistic of a flight is the mean over its steps from the start until the goal
radius is first entered (or the episode ends); the whole-episode mean (hovering at the goal
included) is reported beside it. Writes results.json, results.md, utilization.png (ours beside
the paper) and traces.png (utilization along the reference flights) under
experiments/results/lidar_utilization/.
"""

from __future__ import annotations

import dataclasses
import functools
import sys
import time
from pathlib import Path

import numpy as np

from experiments import common

NAME = "lidar_utilization"
ARENAS = ("6x6", "9x9", "12x12", "open")
PAPER = {"6x6": (0.95, 1.0), "9x9": (0.70, 0.90), "12x12": (0.45, 0.55), "open": None}
"""Figure 8 as the text states it: about 100 %, 70-90 %, about 50 % (the ranges drawn for
"about" are ours, +-5 points); the paper gives no figure for the open arena."""
EVAL_SEED = 2025
REFERENCE_SPEED_MPS = 1.5
WAYPOINT_OFFSET_M = 0.8


# ----------------------------------------------------------------------- flights and scans


def scripted_action(layout, position_xy, phase, max_speed_cmd_mps: float,
                    speed_mps: float = REFERENCE_SPEED_MPS, offset_m: float = WAYPOINT_OFFSET_M):
    """Velocity command (2,) in [-1, 1] of the reference flight, and the next phase.

    Phases: 0 toward (gap_x - offset, gap_mid), 1 toward (gap_x + offset, gap_mid), 2 toward the
    goal (and hover there). A layout without a gap starts in phase 2. Jittable; one trial.
    """
    import jax.numpy as jnp

    wall_x, lo, hi = layout.gap[0], layout.gap[1], layout.gap[2]
    mid = 0.5 * (lo + hi)
    waypoints = jnp.stack([jnp.stack([wall_x - offset_m, mid]), jnp.stack([wall_x + offset_m, mid]),
                           layout.goal])
    phase = jnp.where(layout.has_gap, phase, 2)
    target = waypoints[phase]
    delta = target - position_xy
    dist = jnp.linalg.norm(delta)
    advance = (dist < 0.25) & (phase < 2)
    phase = phase + advance.astype(phase.dtype)
    # Proportional approach, capped at speed_mps: slows into each waypoint and stops at the goal.
    velocity = delta * jnp.minimum(speed_mps / jnp.maximum(dist, 1e-6), 2.0)
    return jnp.clip(velocity / max_speed_cmd_mps, -1.0, 1.0), phase


def fly(env, layouts, act, key, params=None):
    """Fly one episode per layout and record every step's LiDAR utilization.

    Args:
      env: a NavEnv.
      layouts: batched Layout (N trials).
      act: "scripted" (`scripted_action`) or a `Networks`, whose mean action flies with `params`.
    Returns numpy dict: utilization (T, N) share of beams returning at the start of each step,
    alive (T, N) the step belongs to the first episode, reached (T, N) the goal was entered by
    the end of the step, and success / collision (N,) outcomes.
    """
    out = _fly_fn(env, act)(params, layouts, key)
    return {k: np.asarray(v) for k, v in out.items()}


@functools.lru_cache(maxsize=8)
def _fly_fn(env, act):
    """The jitted flight of `fly`, compiled once per (env, actor) and reused across arenas."""
    import jax
    import jax.numpy as jnp

    from mjxnav.sim import lidar
    from mjxnav.learn import rollout

    cfg = env.config
    scripted = isinstance(act, str)

    def run(params, layouts, key):
        n = layouts.start.shape[0]
        state = jax.vmap(env.reset_to)(layouts, jax.random.split(key, n))

        def policy(state, _, phase):
            if scripted:
                action, phase = jax.vmap(scripted_action, (0, 0, 0, None))(
                    state.info["nav"].layout, state.info["nav"].prev_xy, phase, cfg.max_speed_cmd_mps)
            else:
                action = act.act(params, state.obs, None, True)
            return action, phase, None

        def record(step: rollout.Step):
            state = step.next_state
            done = state.done > 0
            reached = jnp.where(done, state.metrics["episode/reached"] > 0, state.info["nav"].reached)
            ranges = env.obs_layout.decode(step.state.obs, "lidar")
            return dict(utilization=lidar.utilization(ranges, cfg.lidar), alive=step.alive,
                        reached=reached | step.state.info["nav"].reached,
                        success=state.metrics["episode/success"] * step.first_end,
                        collision=state.metrics["episode/collision"] * step.first_end)

        out = rollout.rollout(jax.vmap(env.step), policy, state, None, cfg.episode_steps,
                              carry=jnp.zeros((n,), jnp.int32), record=record).records
        out["success"] = out["success"].sum(0)
        out["collision"] = out["collision"].sum(0)
        return out

    return jax.jit(run)


def flight_statistics(flights: dict) -> dict:
    """Utilization figures of a batch of flights from `fly` (see the module docstring)."""
    util, alive, reached = flights["utilization"], flights["alive"], flights["reached"]
    # Steps of the approach: alive and the goal not yet reached at the start of the step.
    reached_before = np.concatenate([np.zeros_like(reached[:1]), reached[:-1]], axis=0)
    approach = alive & ~reached_before
    per_trial_approach = np.array([util[approach[:, i], i].mean() if approach[:, i].any() else np.nan
                                   for i in range(util.shape[1])])
    per_trial_episode = np.array([util[alive[:, i], i].mean() if alive[:, i].any() else np.nan
                                  for i in range(util.shape[1])])
    step_values = util[approach]
    return {
        "trials": int(util.shape[1]),
        "approach_mean": float(np.nanmean(per_trial_approach)),
        "approach_std": float(np.nanstd(per_trial_approach)),
        "approach_p10_p90_steps": [float(np.percentile(step_values, 10)),
                                   float(np.percentile(step_values, 90))] if step_values.size else None,
        "episode_mean": float(np.nanmean(per_trial_episode)),
        "reached_rate": float((reached & alive).any(axis=0).mean()),
        "success_rate": float(flights["success"].mean()),
        "collision_rate": float(flights["collision"].mean()),
    }


def approach_traces(flights: dict) -> np.ndarray:
    """(T, N) utilization along each flight's approach, NaN elsewhere (for traces_figure)."""
    reached = flights["reached"]
    reached_before = np.concatenate([np.zeros_like(reached[:1]), reached[:-1]], axis=0)
    mask = flights["alive"] & ~reached_before
    return np.where(mask, flights["utilization"], np.nan)


def training_statistics(history: dict) -> dict:
    """Utilization of the training episodes from a sweep's history (`common.Sweep.history`):
    the mean over all episodes (chunks weighted by their episode counts) and per chunk."""
    util = np.asarray(history["episode/lidar_utilization"], float)  # (C, S)
    weights = np.maximum(np.asarray(history["episode/count"], float), 0)
    return {
        "mean": float((util * weights).sum() / max(weights.sum(), 1e-9)),
        "last_chunk_mean": float(util[-1].mean()),
        "per_chunk": util.mean(axis=1).tolist(),
        "env_steps": list(history["env_steps"]),
    }


def _saved_history(policies_dir: Path, arena: str) -> dict | None:
    """The training history of `arena` in the results.json next to a wall-size ablation's
    runs folder, if that is where the policies come from."""
    path = policies_dir.parent / "results.json"
    if not path.is_file():
        return None
    doc = common.load_json(path)
    return doc.get("training", {}).get(arena, {}).get("history") or None


# --------------------------------------------------------------------------------- runner


def run(budget_name: str = "small", seeds=(0,), out_dir: str | Path | None = None,
        policies_dir: str | Path | None = None, runs_dir: str | Path | None = None,
        arenas=ARENAS, trials: int | None = None, figures: bool = True,
        backend: str | None = None) -> dict:
    """Measure utilization per arena (see the module docstring); returns results.json."""
    import jax

    from mjxnav import evaluation

    budget = common.get_budget(budget_name, backend)
    trials = trials or budget.config().eval_trials
    out = Path(out_dir) if out_dir else common.RESULTS_DIR / NAME
    runs = Path(runs_dir) if runs_dir else out / "runs"
    record = common.run_record(budget, seeds)
    t_start = time.time()
    env_config = common.train_config(budget, "6x6").env
    env = common.evaluation_env(env_config)
    results, traces, training = {}, {}, {}
    for arena in arenas:
        t0 = time.time()
        layouts = evaluation.scenario_layouts(arena, trials, EVAL_SEED, env.config.arena)
        key = jax.random.PRNGKey(EVAL_SEED)
        reference = fly(env, layouts, "scripted", key)
        entry = {"reference": flight_statistics(reference)}
        traces[arena] = approach_traces(reference)
        source = "none"
        policies = common.load_policies(policies_dir, arena, seeds) if policies_dir else []
        history = None
        if policies:
            source = f"loaded from {policies_dir}"
            history = (common.sweep_history(policies_dir, arena, [seed for seed, _ in policies])
                       or _saved_history(Path(policies_dir), arena))
        else:
            config = common.train_config(budget, arena, seeds[0])
            common.log(f"training {arena}: {len(seeds)} seed(s) x {config.ppo.total_timesteps:,} steps")
            sweep = common.train_sweep(config, seeds, runs)
            policies = list(zip(seeds, sweep.policies))
            source = f"trained here ({budget.name} budget)"
            history = sweep.history
            training[arena] = {"config": common.config_record(config), "train_wall_s": sweep.train_s,
                               "compile_s": sweep.compile_s, "nan_seeds": sweep.nan_seeds}
        if history:
            entry["training"] = training_statistics(history)
        per_seed = []
        for seed, policy in policies:
            policy_config = dataclasses.replace(policy.env_config, scenario=env.config.scenario)
            policy_env = env if policy_config == env.config else common.evaluation_env(policy_config)
            flights = fly(policy_env, layouts, policy.networks, key, policy.params)
            per_seed.append({"seed": seed, **flight_statistics(flights)})
        if per_seed:
            entry["policy"] = {
                "source": source,
                "approach_mean": float(np.mean([s["approach_mean"] for s in per_seed])),
                "episode_mean": float(np.mean([s["episode_mean"] for s in per_seed])),
                "reached_rate": float(np.mean([s["reached_rate"] for s in per_seed])),
                "per_seed": per_seed,
            }
        entry["paper"] = PAPER.get(arena)
        entry["wall_s"] = time.time() - t0
        results[arena] = entry
        common.log(f"{arena}: reference {100 * entry['reference']['approach_mean']:.0f} %"
                   + (f", policy {100 * entry['policy']['approach_mean']:.0f} %" if per_seed else "")
                   + (f", training {100 * entry['training']['mean']:.0f} %" if "training" in entry else "")
                   + f" ({entry['wall_s']:.0f} s)")
    doc = {
        "experiment": NAME,
        **record,
        "trials": trials,
        "eval_seed": EVAL_SEED,
        "arenas": list(arenas),
        "reference_flight": {"speed_mps": REFERENCE_SPEED_MPS, "waypoint_offset_m": WAYPOINT_OFFSET_M,
                             "description": "start -> gap - offset -> gap + offset -> goal, "
                                            "proportional velocity command capped at speed_mps"},
        "paper": {"figure_8": {"6x6": "about 100 %", "9x9": "70-90 %", "12x12": "about 50 %"},
                  "source": "the paper (docs/sources.md), Section 4.2"},
        "results": results,
        "training": training,
        "wall_s": time.time() - t_start,
    }
    markdown = tables(doc)
    common.write_outputs(out, doc, markdown)
    if figures:
        write_figures(doc, traces, out, env.config.control_period_s)
    common.log(f"wrote {out} ({doc['wall_s'] / 60:.1f} min)")
    print(markdown)
    return doc


def ordered(doc: dict) -> dict:
    """doc["results"] in arena order (results.json stores its keys sorted)."""
    res = doc["results"]
    return {a: res[a] for a in doc.get("arenas", ARENAS + ("random",)) if a in res}


def tables(doc: dict) -> str:
    res = ordered(doc)
    b = doc["budget"]
    lines = [
        f"# LiDAR effective utilization per arena ({b['name']} budget)", "",
        "Share of the 417 beams returning within 5 m. *Reference*: a scripted flight start -> gap -> "
        f"goal at up to {doc['reference_flight']['speed_mps']} m/s (no policy); *policy*: the policy "
        "trained in that arena, policy mean; both over the approach (start until the goal radius is "
        f"first entered), {doc['trials']} held-out trials (evaluation seed {doc['eval_seed']}). "
        "*Training*: the training episodes' own mean (stochastic policy, whole episodes).", "",
        "| arena | reference (approach) | reference (whole episode) | policy (approach) | "
        "policy (whole episode) | training | paper (Figure 8) |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    paper_text = doc["paper"]["figure_8"]
    for arena, e in res.items():
        r = e["reference"]
        p = e.get("policy")
        t = e.get("training")
        lines.append(
            f"| {arena} | {common.pct(r['approach_mean'])} (p10-p90 of steps "
            f"{common.pct(r['approach_p10_p90_steps'][0])}-{common.pct(r['approach_p10_p90_steps'][1])}) | "
            f"{common.pct(r['episode_mean'])} | {common.pct(p['approach_mean']) if p else '-'} | "
            f"{common.pct(p['episode_mean']) if p else '-'} | {common.pct(t['mean']) if t else '-'} | "
            f"{paper_text.get(arena, '-')} |")
    lines += ["", "Reference flights reached the goal in "
              + ", ".join(f"{a} {common.pct(e['reference']['reached_rate'])}" for a, e in res.items())
              + " of trials (collisions " + ", ".join(f"{a} {common.pct(e['reference']['collision_rate'])}"
                                                      for a, e in res.items()) + ")."]
    if any("policy" in e for e in res.values()):
        lines += ["", "Policies: " + "; ".join(
            f"{a}: {e['policy']['source']}, reached {common.pct(e['policy']['reached_rate'])}"
            for a, e in res.items() if "policy" in e) + "."]
    if b["name"] != "full":
        lines += ["", f"The policies of the {b['name']} budget are barely trained: their flights "
                  "are not the paper's, so the reference column is the policy-independent figure."]
    m = doc["machine"]
    lines += ["", f"Machine: {m['backend']} ({m['device_kind']}, {m['cpu_count']} CPUs); total "
              f"{doc['wall_s'] / 60:.1f} min."]
    return "\n".join(lines)


def write_figures(doc: dict, traces: dict, out: Path, dt_s: float) -> list[Path]:
    from mjxnav.viz import plots

    res = ordered(doc)
    arenas = list(res)
    paper = [None if PAPER.get(a) is None else [100 * v for v in PAPER[a]] for a in arenas]
    fig = plots.comparison_figure(arenas, [100 * res[a]["reference"]["approach_mean"] for a in arenas],
                                  None, paper, ylabel="beams returning within 5 m (%)",
                                  title="LiDAR utilization: reference flights (ours) vs Figure 8",
                                  ours_label="ours, reference flight", ylim=(0, 105))
    if any("policy" in res[a] for a in arenas):
        ax = fig.axes[0]
        xs = [i for i, a in enumerate(arenas) if "policy" in res[a]]
        ax.plot([x - 0.19 for x in xs], [100 * res[arenas[x]]["policy"]["approach_mean"] for x in xs],
                "D", color="tab:orange", ms=6, label="ours, policy", zorder=4)
        ax.legend(fontsize=8)
    paths = [plots.save(fig, out / "utilization.png")]
    bands = {a: PAPER[a] for a in arenas if PAPER.get(a)}
    paths.append(plots.save(plots.traces_figure(traces, dt_s, title="reference flights: beams returning "
                                                "along the approach (mean, 10-90 %)", bands=bands),
                            out / "traces.png"))
    return paths


def main(argv=None) -> int:
    p = common.experiment_parser(NAME, __doc__, seeds="0",
                                 seeds_help="seeds of the policies (trained or loaded)")
    p.add_argument("--policies", default=None,
                   help="policies to use instead of training: a folder of <arena>-seed<s>/ policy folders or of finished mjxnav.sweep folders <arena>/")
    p.add_argument("--arenas", default=",".join(ARENAS))
    args = p.parse_args(argv)
    try:
        seeds = common.check_common_args(args)
        arenas = tuple(a.strip() for a in args.arenas.split(",") if a.strip())
        if not arenas or any(a not in ARENAS + ("random",) for a in arenas):
            raise ValueError(f"--arenas must list names from {', '.join(ARENAS)}, random (got {args.arenas!r})")
        if args.policies and not Path(args.policies).is_dir():
            raise ValueError(f"--policies: no such folder {args.policies}")
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    run(args.budget, seeds, args.out, args.policies, args.runs, arenas, args.trials,
        backend=args.backend)
    return 0


if __name__ == "__main__":
    sys.exit(main())
