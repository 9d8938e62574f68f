"""Side-by-side comparison of training recipes for the randomized environment (issue: a policy
that navigates). Each variant is a set of config overrides on a base: the `gpu` preset with its
recipe's levers off (the straight-line signed distance, a critic that reads the observation, the
15 m goal scale, no R_clear), as the variants below were first compared; each is trained
as one `mjxnav.sweep` (all its seeds in one vmapped program) and evaluated on the same held-out
random layouts, so the variants differ in nothing but their overrides.

    python -m experiments.recipe --variants base,path,path_priv --seeds 0,1 --out DIR \\
        [--backend rigid] [--num-envs 4096] [--steps 200000000] [--eval-every 8]

Writes DIR/<variant>/ (the sweep's files, see `mjxnav.sweep`), and DIR/comparison.{json,md,png}:
per variant the mean held-out success over seeds, each seed's rate, the pooled 95 % interval, and
the curves of held-out success against env steps and against training wall time.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

VARIANTS: dict[str, dict] = {
    # The gpu preset's levers off (BASE_OFF), with the settings that did best in the first H100
    # runs (4096 envs, lr 1e-3).
    "base": {},
    # R_dis on the shortest path through the gap instead of the straight line.
    "path": {"env.reward.distance_mode": "path"},
    # ... and a critic that also reads the layout (path distance, where the gap is, time left).
    "path_priv": {"env.reward.distance_mode": "path", "ppo.privileged_critic": True},
    # ... and 256-256 networks.
    "path_priv_256": {"env.reward.distance_mode": "path", "ppo.privileged_critic": True,
                      "ppo.hidden_sizes": (256, 256)},
    "priv": {"ppo.privileged_critic": True},
    "path_priv_g995": {"env.reward.distance_mode": "path", "ppo.privileged_critic": True,
                       "ppo.gamma": 0.995},
}
"""Variant name -> overrides ("section.field" -> value) of the base config."""

BASE_OFF: dict = {"env.scenario": "random", "env.reward.distance_mode": "signed",
                  "env.reward.k_clear": 0.0, "env.reward.clear_lookahead_s": 0.0,
                  "env.goal_scale_m": 15.0, "ppo.privileged_critic": False,
                  "ppo.lidar_encoder": "mlp", "ppo.hidden_sizes": (64, 64)}
"""What `base_config` turns off in the `gpu` preset: the levers its recipe added
(`experiments/results/recipe/`), so that every variant here is measured against the same base."""


def base_config(backend: str, num_envs: int, steps: int, eval_every: int, trials: int):
    from mjxnav.config import preset

    cfg = apply(preset("gpu"), BASE_OFF)
    return dataclasses.replace(
        cfg, env=dataclasses.replace(cfg.env, backend=backend),
        ppo=dataclasses.replace(cfg.ppo, num_envs=num_envs, learning_rate=1e-3, total_timesteps=steps),
        eval_every_chunks=eval_every, eval_trials=trials, progress=False)


def apply(cfg, overrides: dict):
    """cfg with "section.field" (or "env.reward.field") overrides applied (`mjxnav.config.override`)."""
    from mjxnav.config import override

    return override(cfg, overrides)


def main(argv=None) -> int:
    import numpy as np

    from mjxnav.viz import plots
    from mjxnav.cli import sweep as sweep_cli
    from mjxnav.runs import sweep
    from mjxnav.runs import sweep_report
    from mjxnav.learn.checkpoint import atomic_write, atomic_write_json, jsonable
    from mjxnav.config import ConfigError, validate

    p = argparse.ArgumentParser(prog="python -m experiments.recipe", description=__doc__.split("\n\n")[0])
    p.add_argument("--variants", default="base,path,path_priv")
    p.add_argument("--seeds", default="0,1")
    p.add_argument("--backend", default="mjx")
    p.add_argument("--num-envs", type=int, default=4096)
    p.add_argument("--steps", type=int, default=200_000_000)
    p.add_argument("--eval-every", type=int, default=8, help="chunks between held-out evaluations")
    p.add_argument("--trials", type=int, default=1000)
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    try:
        names = [v for v in args.variants.split(",") if v]
        unknown = [v for v in names if v not in VARIANTS]
        if unknown or not names:
            raise ConfigError(f"--variants must name some of {', '.join(VARIANTS)} (got {args.variants!r})")
        seeds = sweep_cli.parse_seeds(args.seeds)
        for flag, value, low in (("--num-envs", args.num_envs, 1), ("--steps", args.steps, 1),
                                 ("--eval-every", args.eval_every, 0), ("--trials", args.trials, 1)):
            if not low <= value < 2**31:
                raise ConfigError(f"{flag} must be a whole number in [{low}, 2**31) (got {value})")
        base = base_config(args.backend, args.num_envs, args.steps, args.eval_every, args.trials)
        configs = {v: validate(apply(base, VARIANTS[v])) for v in names}
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    rows = {}
    for name, cfg in configs.items():
        members = sweep.make_members(seeds, {})
        sweep_log = lambda msg, n=name: print(f"[{n}] {msg}", file=sys.stderr, flush=True)  # noqa: E731
        result = sweep.run_sweep(cfg, members, sweep_log)
        sweep_report.write_outputs(out / name, cfg, result, ["python -m experiments.recipe", *(argv or sys.argv[1:])])
        group = sweep_report.aggregate(result.members, result.finals)["base"]
        rows[name] = {"overrides": {k: list(v) if isinstance(v, tuple) else v for k, v in VARIANTS[name].items()},
                      **group, "timing": result.timing,
                      "curve_steps": result.curves["eval"]["env_steps"],
                      "curve_wall_s": result.curves["eval"]["wall_s"],
                      "curve_success": result.curves["eval"]["success"]}
        print(f"[{name}] success {100 * group['success_rate']:.1f} % "
              f"(seeds {[round(100 * v) for v in group['success_rate_seeds']]}), collision "
              f"{100 * group['collision_rate']:.1f} %, timeout {100 * group['timeout_rate']:.1f} %",
              file=sys.stderr, flush=True)
        # Written after every variant, so a call stopped by its time limit keeps what finished.
        atomic_write_json(out / "comparison.json", jsonable({"seeds": seeds, "args": vars(args),
                                                                     "variants": rows}))
    lines = ["| variant | overrides | success (mean of seeds) | per seed | pooled 95 % CI | collision | timeout | train s | M steps/s |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, r in rows.items():
        ov = ", ".join(f"{k}={v}" for k, v in r["overrides"].items()) or "-"
        rate = r["timing"]["steps_per_s_all_members"]
        lines.append(f"| {name} | {ov} | {100 * r['success_rate']:.1f} % | "
                     f"{' / '.join(f'{100 * v:.0f}' for v in r['success_rate_seeds'])} | "
                     f"[{100 * r['success_ci95'][0]:.0f}, {100 * r['success_ci95'][1]:.0f}] | "
                     f"{100 * r['collision_rate']:.1f} % | {100 * r['timeout_rate']:.1f} % | "
                     f"{r['timing']['train_s']:.0f} | {rate / 1e6 if rate else float('nan'):.2f} |")
    atomic_write(out / "comparison.md", ("\n".join(lines) + "\n").encode())
    fig = plots.new_figure(11.0, 4.2)
    ax_steps, ax_wall = fig.subplots(1, 2)
    for i, (name, r) in enumerate(rows.items()):
        succ = np.asarray(r["curve_success"]) * 100  # (E, S)
        for ax, x in ((ax_steps, np.asarray(r["curve_steps"]) / 1e6), (ax_wall, np.asarray(r["curve_wall_s"]))):
            ax.plot(x, succ.mean(axis=1), "-o", ms=3, color=f"C{i}", label=name)
            ax.fill_between(x, succ.min(axis=1), succ.max(axis=1), color=f"C{i}", alpha=0.15)
    ax_steps.set_xlabel("env steps per seed (M)")
    ax_wall.set_xlabel("training wall time, s (compile included, evaluations excluded)")
    for ax in (ax_steps, ax_wall):
        ax.set_ylabel("held-out success (%)")
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
    ax_steps.legend(fontsize=7)
    fig.suptitle(f"recipes on {args.backend}, {len(seeds)} seeds (line: mean, band: min-max)", fontsize=9)
    plots.save(fig, out / "comparison.png")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
