"""Success of a trained policy under each sim-to-real perturbation, magnitude by magnitude.

    python -m experiments.robustness --policy policies/cpu --scenario 6x6 --trials 100 \\
        --out experiments/results/robustness/cpu

Every point of the sweep (`SWEEP`: one perturbation of `EnvConfig.randomization` at one fixed
magnitude, the others off) flies the same `--trials` held-out layouts of `--scenario` (those of
`python -m mjxnav.evaluate --seed SEED`), with the policy mean, so the points differ only in the
perturbation. A sign or direction the magnitude leaves open (angle offsets, wind, start
velocity) is drawn per trial, the same draw at every magnitude. Beside the sweep:

- nominal: the environment with randomization off (the program the policy was trained in);
- zero: randomization on with every value zero (must match nominal: a check of the harness);
- moderate (`MODERATE`): the perturbations at once, at magnitudes a careful real setup might
  meet: 5 cm of LiDAR range noise, 5 % dropout, 2 control steps of observation latency, mass
  drawn per trial in +-15 %, 1 m/s (std per axis) of wind gusts.

and, from the nominal flights, the heading drift (`mjxnav.evaluate.heading_drift_deg`: how far
the heading turned away from the start heading the controller holds) with the success and
collision rates of the trials binned by their largest drift (`drift_table`): what the drift of
the policy's own flight costs, beside the constant offsets of `yaw_offset_deg`.

All points of a program structure (the latency pipelines' length and the ground-hit flag are
fixed at build time) fly in batches of `--batch` environments of one compiled rollout
(`mjxnav.evaluate.run_trials` with explicit per-trial `perturbations`).

`--obs-frame world|heading` flies the policy with that `EnvConfig.obs_frame` instead of its
own (the heading frame: goal offset, velocity and action turned with the vehicle's yaw).

Writes results.json (every point's `mjxnav.evaluate.summarize` figures, the command, versions,
machine, timing), results.md (the tables) and success.png (success vs magnitude per perturbation,
95 % Wilson intervals, nominal as the dashed band).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from experiments import common
from mjxnav.errors import check_count

NAME = "robustness"

SWEEP = {
    "lidar_noise": (0.02, 0.05, 0.1, 0.2),
    "lidar_noise_frac": (0.02, 0.05, 0.1),
    "lidar_dropout": (0.05, 0.1, 0.2, 0.4),
    "lidar_offset_deg": (2.0, 5.0, 10.0),
    "lidar_ground_hits": (1,),
    "obs_latency": (1, 2, 3),
    "action_latency": (1, 2, 3),
    "mass": (-0.2, -0.1, 0.1, 0.2),
    "thrust": (-0.1, -0.05, 0.05, 0.1),
    "motor_tau": (-0.3, 0.3),
    "wind": (0.5, 1.0, 2.0),
    "gust": (0.5, 1.0, 2.0),
    "yaw_offset_deg": (5.0, 10.0, 20.0, 30.0, 45.0),
    "start_speed": (0.5, 1.0, 2.0),
    "pos_noise": (0.02, 0.05, 0.1),
    "vel_noise": (0.05, 0.1, 0.2),
    "pos_bias": (0.1, 0.2, 0.5),
    "vel_bias": (0.05, 0.1, 0.2),
}
"""Perturbation (a field of `RandomizationConfig`) -> the magnitudes swept (0 is the nominal)."""

UNITS = {"lidar_noise": "m (std)", "lidar_noise_frac": "of the range (std)",
         "lidar_dropout": "per beam", "lidar_offset_deg": "deg", "lidar_ground_hits": "on",
         "obs_latency": "steps of 20 ms", "action_latency": "steps of 20 ms",
         "mass": "relative", "thrust": "relative", "motor_tau": "relative",
         "wind": "m/s, constant", "gust": "m/s (std per axis)", "yaw_offset_deg": "deg",
         "start_speed": "m/s", "pos_noise": "m (std)", "vel_noise": "m/s (std)",
         "pos_bias": "m (std)", "vel_bias": "m/s (std)"}

MODERATE = {"lidar_noise": (0.05, 0.05), "lidar_dropout": (0.05, 0.05), "obs_latency": (2, 2),
            "mass": (-0.15, 0.15), "gust": (1.0, 1.0)}
"""The moderate grid: these perturbations together (mass drawn per trial in the range)."""

DRIFT_BINS = (0.0, 2.0, 5.0, 10.0, 20.0, 180.0)
"""Edges (deg) of the bins of a trial's largest heading drift in nominal flight (`drift_table`)."""

STRUCTURE = {"obs_latency": (0, 3), "action_latency": (0, 3)}
"""Ranges that size the sweep's program (room for every latency); values come per trial."""


def point_config(name: str | None, value=None, base: dict | None = None):
    """The RandomizationConfig of one point: `base` ranges plus `name` fixed at `value` (the
    config checks itself: an out-of-range point raises a ConfigError naming the field)."""
    from mjxnav.config import RandomizationConfig

    fields = dict(base or {})
    if name == "lidar_ground_hits":
        fields[name] = bool(value)
    elif name is not None:
        fields[name] = (value, value)
    return RandomizationConfig(**fields)


def points(sweep=SWEEP):
    """[(label, family, magnitude, RandomizationConfig)] of the whole sweep, zero and moderate
    first."""
    out = [("zero", None, 0, point_config(None)),
           ("moderate", "moderate", None, point_config(None, base=MODERATE))]
    for name, values in sweep.items():
        out += [(f"{name}={v:g}", name, v, point_config(name, v)) for v in values]
    return out


def drift_table(outcome: dict, bins=DRIFT_BINS) -> list[dict]:
    """Success and collision rates (95 % Wilson intervals) of the trials grouped by their largest
    heading drift (`max_heading_drift_deg` of `mjxnav.evaluate`), one row per bin [lo, hi)."""
    from mjxnav.evaluation.stats import wilson_interval

    drift = np.asarray(outcome["max_heading_drift_deg"], np.float64)
    rows = []
    for lo, hi in zip(bins[:-1], bins[1:]):
        hit = (drift >= lo) & (drift < hi)
        n = int(hit.sum())
        row = {"lo_deg": lo, "hi_deg": hi, "trials": n}
        for name in ("success", "collision"):
            k = int(round(float(np.asarray(outcome[name])[hit].sum())))
            row[f"{name}_rate"] = k / n if n else None
            row[f"{name}_ci95"] = list(wilson_interval(k, n)) if n else None
        rows.append(row)
    return rows


def fly_points(policy, env_config, layouts, pts, seed: int, batch: int, progress=common.log):
    """{label: Rollout outcome (numpy, per trial)} of every point; the points of one program
    structure (ground hits on or off) share one compiled rollout of `batch` environments."""
    import jax
    import jax.numpy as jnp

    from mjxnav import evaluation
    from mjxnav.task import randomize
    from mjxnav.config import RandomizationConfig
    from mjxnav.task.env import NavEnv

    trials = int(layouts.start.shape[0])
    keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), 15), trials)
    outcomes = {}
    for hits in sorted({p[3].lidar_ground_hits for p in pts}):
        group = [p for p in pts if p[3].lidar_ground_hits == hits]
        structure = RandomizationConfig(lidar_ground_hits=hits, **STRUCTURE)
        env = NavEnv(dataclasses.replace(env_config, randomization=structure))
        draws = [jax.jit(jax.vmap(lambda k, c=c: randomize.draw(k, c)))(keys) for *_, c in group]
        stacked = jax.tree_util.tree_map(lambda *x: np.concatenate([np.asarray(a) for a in x]), *draws)
        tiled = jax.tree_util.tree_map(lambda x: np.concatenate([np.asarray(x)] * len(group)), layouts)
        total = trials * len(group)
        size = min(batch, total)
        chunks = []
        for start in range(0, total, size):
            idx = np.arange(start, start + size) % total  # the last batch wraps round: one shape
            take = lambda x, idx=idx: jnp.asarray(x[idx])  # noqa: E731
            t0 = time.time()
            rollout = evaluation.run_trials(policy, env, jax.tree_util.tree_map(take, tiled), seed,
                                          True, perturbations=jax.tree_util.tree_map(take, stacked))
            n_new = min(size, total - start)
            chunks.append({k: np.asarray(v)[:n_new] for k, v in rollout.outcome.items()})
            progress(f"ground hits {'on' if hits else 'off'}: {start + n_new}/{total} trials "
                     f"({time.time() - t0:.0f} s for {size})")
        flat = {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}
        for i, (label, *_rest) in enumerate(group):
            outcomes[label] = {k: v[i * trials:(i + 1) * trials] for k, v in flat.items()}
    return outcomes


def run(policy_path: str, scenario: str = "6x6", trials: int = 100, seed: int = 0,
        out_dir: str | Path | None = None, batch: int = 500, sweep=SWEEP, figures: bool = True,
        argv=None, obs_frame: str | None = None) -> dict:
    """Fly the sweep (see the module docstring) and write its outputs; returns results.json.
    `obs_frame` overrides the policy's `EnvConfig.obs_frame`."""
    import jax

    from mjxnav import evaluation
    from mjxnav.learn.checkpoint import device_info, load_policy, versions
    from mjxnav.config import to_dict
    from mjxnav.task.env import NavEnv

    t_start = time.time()
    policy = load_policy(policy_path)
    env_config = policy.env_config
    if obs_frame is not None:
        env_config = dataclasses.replace(env_config, obs_frame=obs_frame)
    out = Path(out_dir) if out_dir else common.RESULTS_DIR / NAME
    layouts = evaluation.scenario_layouts(scenario, trials, seed, env_config.arena)
    common.log(f"{policy_path}: {scenario}, {trials} trials per point, {env_config.obs_frame} frame")
    nominal_env = NavEnv(dataclasses.replace(env_config, randomization=point_config(None)))
    nominal = evaluation.run_trials(policy, nominal_env, layouts, seed).outcome
    summaries = {"nominal": evaluation.summarize({k: np.asarray(v) for k, v in nominal.items()})}
    pts = points(sweep)
    outcomes = fly_points(policy, env_config, layouts, pts, seed, batch)
    for label, *_rest in pts:
        summaries[label] = evaluation.summarize(outcomes[label])
    for s in summaries.values():
        s["episode_length_s"] *= env_config.control_period_s
    doc = {
        "policy": policy.source,
        "scenario": scenario,
        "trials_per_point": trials,
        "seed": seed,
        "deterministic": True,
        "obs_frame": env_config.obs_frame,
        "command": "python -m experiments.robustness " + " ".join(sys.argv[1:] if argv is None else argv),
        "sweep": {k: list(v) for k, v in sweep.items()},
        "units": UNITS,
        "moderate": {"ranges": {k: list(v) for k, v in MODERATE.items()}},
        "points": {label: {"family": fam, "magnitude": mag, "randomization": to_dict(cfg)}
                   for label, fam, mag, cfg in pts},
        "summaries": summaries,
        "heading_drift": drift_table(nominal),
        "env_config": to_dict(env_config),
        "versions": versions(),
        "device": device_info(),
        "wall_s": round(time.time() - t_start, 1),
        "jax_devices": [str(d) for d in jax.devices()],
    }
    common.write_outputs(out, doc, markdown(doc))
    if figures:
        figure(doc, out / "success.png")
    common.log(f"wrote {out} in {doc['wall_s']:.0f} s")
    return doc


def _rate(s, key="success"):
    return common.pct(s[f"{key}_rate"], s[f"{key}_ci95"])


def markdown(doc: dict) -> str:
    """The tables of results.md."""
    s = doc["summaries"]
    n = doc["trials_per_point"]
    frame = doc.get("obs_frame", "world")
    lines = [f"Policy `{doc['policy']}` ({frame} frame), scenario `{doc['scenario']}`, {n} "
             f"trials per point (the same held-out layouts at every point, seed {doc['seed']}), "
             "policy mean. Rates with "
             "95 % Wilson intervals.", "", f"Command: `{doc['command']}`", "",
             "| condition | success | collision | timeout |", "| --- | --- | --- | --- |"]
    mod = ", ".join(f"{k} {v[0]:g}" if v[0] == v[1] else f"{k} {v[0]:g}..{v[1]:g}"
                    for k, v in doc["moderate"]["ranges"].items())
    for label, text in (("nominal", "nominal (randomization off)"),
                        ("zero", "randomization on, every value 0"),
                        ("moderate", f"moderate grid: {mod}")):
        lines.append(f"| {text} | {_rate(s[label])} | {_rate(s[label], 'collision')} | "
                     f"{_rate(s[label], 'timeout')} |")
    lines += ["", "| perturbation | magnitude | success | collision | timeout | time to goal s |",
              "| --- | --- | --- | --- | --- | --- |"]
    for name, values in doc["sweep"].items():
        for v in values:
            p = s[f"{name}={v:g}"]
            ttg = "-" if p["time_to_goal_s"] is None else f"{p['time_to_goal_s']:.2f}"
            lines.append(f"| {name} ({doc['units'][name]}) | {v:g} | {_rate(p)} | "
                         f"{_rate(p, 'collision')} | {_rate(p, 'timeout')} | {ttg} |")
    nominal = s["nominal"]
    if "heading_drift" in doc and "heading_drift_deg" in nominal:
        lines += ["", f"Heading drift in nominal flight (each trial's largest turn away from its "
                  f"start heading, which the controller holds): mean {nominal['heading_drift_deg']:.1f} "
                  f"deg, 90th percentile {nominal['heading_drift_p90_deg']:.1f}, maximum "
                  f"{nominal['heading_drift_max_deg']:.1f}. Trials by that drift:", "",
                  "| largest drift, deg | trials | success | collision |", "| --- | --- | --- | --- |"]
        for row in doc["heading_drift"]:
            if row["trials"]:
                lines.append(f"| {row['lo_deg']:g} to {row['hi_deg']:g} | {row['trials']} | "
                             f"{common.pct(row['success_rate'], row['success_ci95'])} | "
                             f"{common.pct(row['collision_rate'], row['collision_ci95'])} |")
    return "\n".join(lines)


def figure(doc: dict, path: Path) -> Path:
    """success.png: success vs magnitude per perturbation, 95 % Wilson intervals."""
    from mjxnav.viz import plots

    s = doc["summaries"]
    names = list(doc["sweep"])
    cols = 6
    rows = -(-len(names) // cols)
    fig = plots.new_figure(2.4 * cols, 2.1 * rows)
    axes = fig.subplots(rows, cols, squeeze=False)
    nominal = s["nominal"]
    for ax, name in zip(axes.ravel(), names):
        pairs = sorted([(0.0, nominal)] + [(float(v), s[f"{name}={v:g}"]) for v in doc["sweep"][name]],
                       key=lambda pair: pair[0])
        xs, pts = [x for x, _ in pairs], [p for _, p in pairs]
        y = np.array([100 * p["success_rate"] for p in pts])
        lo = np.array([100 * p["success_ci95"][0] for p in pts])
        hi = np.array([100 * p["success_ci95"][1] for p in pts])
        ax.axhspan(100 * nominal["success_ci95"][0], 100 * nominal["success_ci95"][1],
                   color="0.9", zorder=0)
        ax.errorbar(xs, y, yerr=[y - lo, hi - y], fmt="o-", ms=3, capsize=2, color="tab:blue")
        ax.set_ylim(-3, 103)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel(doc["units"][name], fontsize=7)
        ax.tick_params(labelsize=7)
    for ax in axes.ravel()[len(names):]:
        ax.set_visible(False)
    mod = s["moderate"]
    fig.suptitle(f"{doc['policy']} on {doc['scenario']}: success % vs magnitude ({doc['trials_per_point']} "
                 f"trials per point, 95 % Wilson); nominal {_rate(nominal)}, moderate grid {_rate(mod)}",
                 fontsize=9)
    return plots.save(fig, path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog=f"python -m experiments.{NAME}", description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", required=True, help="run directory, policy folder or checkpoint")
    p.add_argument("--scenario", default="6x6", help="scenario of the held-out layouts (default 6x6)")
    p.add_argument("--trials", type=int, default=100, help="trials per point (default 100)")
    p.add_argument("--seed", type=int, default=0, help="seed of the layouts and draws (default 0)")
    p.add_argument("--out", default=None, help=f"output folder (default experiments/results/{NAME})")
    p.add_argument("--batch", type=int, default=500, help="environments per compiled rollout")
    p.add_argument("--only", default=None, help="comma-separated perturbations to sweep (default all)")
    p.add_argument("--obs-frame", choices=("world", "heading"), default=None,
                   help="fly with this EnvConfig.obs_frame (default: the policy's own)")
    p.add_argument("--no-figures", action="store_true", help="skip success.png")
    try:
        args = p.parse_args(argv)
    except SystemExit as e:
        return int(e.code or 0)
    from mjxnav.learn.checkpoint import CheckpointError, load_policy

    try:
        common.check_scenario(args.scenario)
        check_count(args.trials, "--trials", 1, common.MAX_TRIALS)
        check_count(args.batch, "--batch", 1, common.MAX_TRIALS)
        check_count(args.seed, "--seed", 0)
        sweep = SWEEP
        if args.only:
            names = [n.strip() for n in args.only.split(",") if n.strip()]
            bad = [n for n in names if n not in SWEEP]
            if bad or not names:
                raise ValueError(f"--only must list names from {', '.join(SWEEP)} (got {args.only!r})")
            sweep = {n: SWEEP[n] for n in names}
        load_policy(args.policy)
    except (ValueError, CheckpointError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    run(args.policy, args.scenario, args.trials, args.seed, args.out, args.batch, sweep,
        not args.no_figures, argv, args.obs_frame)
    return 0


if __name__ == "__main__":
    sys.exit(main())
