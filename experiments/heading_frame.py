"""A start heading offset flown in the world and in the heading frame (`EnvConfig.obs_frame`),
and what the heading frame turns it into.

    python -m experiments.heading_frame --policy policies/cpu --trials 100 \\
        --out experiments/results/robustness/heading_frame

On the same `--trials` held-out layouts of `--scenario` (those of `python -m mjxnav.evaluate
--seed SEED`), policy mean, every offset of `OFFSETS_DEG` is flown with either sign (two flights
per layout, so the rates of a row pool 2 x trials flights):

- world: obs_frame "world" (the paper's observation), start heading turned by the offset;
- heading: obs_frame "heading", the same starts;
- turned arena: obs_frame "heading", the start heading the layout's, the arena turned by minus
  the offset about the start. The heading frame makes the two the same flight, turned
  (`tests/test_env.py` checks the paths agree to micrometres): the policy sees the arena
  turned the other way about itself. `same_outcome` counts the flights where "heading" and
  "turned arena" end alike (success, collision or timeout).

The offset is the layout's start heading (`Layout.start_yaw`), which is what the
`yaw_offset_deg` perturbation of `mjxnav.task.randomize` sets; randomization stays off.

Writes results.json (each row's `mjxnav.evaluate.summarize` figures, the command, versions,
machine, timing) and results.md (the table).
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

NAME = "heading_frame"

OFFSETS_DEG = (0.0, 10.0, 20.0, 30.0)
"""Start heading offsets flown, deg (each with both signs)."""

VARIANTS = ("world", "heading", "turned_arena")


def starts(layouts, offsets_rad):
    """(offset layouts, turned layouts), each the layouts repeated once per offset (K offsets
    of N layouts: leading axis K * N, offset-major)."""
    import jax
    import jax.numpy as jnp

    from mjxnav.sim import arena

    n = int(layouts.start.shape[0])
    angle = jnp.repeat(jnp.asarray(offsets_rad, jnp.float32), n)
    tiled = jax.tree_util.tree_map(lambda x: jnp.concatenate([x] * len(offsets_rad)), layouts)
    offset = tiled.replace(start_yaw=tiled.start_yaw + angle)
    # The whole scene turned back by the offset: the start heading the layout's again.
    turned = jax.vmap(lambda lay, a: arena.turned(lay, -a, lay.start))(offset, angle)
    return offset, turned


def run(policy_path: str, scenario: str = "6x6", trials: int = 100, seed: int = 0,
        out_dir: str | Path | None = None, offsets_deg=OFFSETS_DEG, argv=None) -> dict:
    """Fly every variant at every offset (see the module docstring), write the outputs and
    return results.json."""
    from mjxnav import evaluation
    from mjxnav.learn.checkpoint import device_info, load_policy, versions
    from mjxnav.config import to_dict
    from mjxnav.task.env import NavEnv

    t_start = time.time()
    policy = load_policy(policy_path)
    base = policy.env_config
    out = Path(out_dir) if out_dir else common.RESULTS_DIR / "robustness" / NAME
    layouts = evaluation.scenario_layouts(scenario, trials, seed, base.arena)
    signed = [s * np.deg2rad(d) for d in offsets_deg for s in (1.0, -1.0)]
    offset, turned = starts(layouts, signed)
    flights = {"world": ("world", offset), "heading": ("heading", offset),
               "turned_arena": ("heading", turned)}
    outcomes = {}
    for variant, (frame, lays) in flights.items():
        t0 = time.time()
        env = NavEnv(dataclasses.replace(base, obs_frame=frame))
        rollout = evaluation.run_trials(policy, env, lays, seed)
        outcomes[variant] = {k: np.asarray(v) for k, v in rollout.outcome.items()}
        common.log(f"{variant}: {len(signed) * trials} flights in {time.time() - t0:.0f} s")
    rows = {}
    for i, deg in enumerate(offsets_deg):
        idx = np.arange(2 * i * trials, 2 * (i + 1) * trials)  # both signs of this offset
        row = {v: evaluation.summarize({k: x[idx] for k, x in outcomes[v].items()}) for v in VARIANTS}
        for s in row.values():
            s["episode_length_s"] *= base.control_period_s
        ends = lambda o: (o["success"][idx] > 0, o["collision"][idx] > 0)  # noqa: E731
        same = [a == b for a, b in zip(ends(outcomes["heading"]), ends(outcomes["turned_arena"]))]
        row["same_outcome"] = int(np.sum(same[0] & same[1]))
        rows[f"{deg:g}"] = row
    doc = {
        "policy": policy.source,
        "scenario": scenario,
        "trials": trials,
        "flights_per_row": 2 * trials,
        "seed": seed,
        "deterministic": True,
        "offsets_deg": list(offsets_deg),
        "command": "python -m experiments.heading_frame " + " ".join(sys.argv[1:] if argv is None else argv),
        "rows": rows,
        "env_config": to_dict(base),
        "versions": versions(),
        "device": device_info(),
        "wall_s": round(time.time() - t_start, 1),
    }
    common.write_outputs(out, doc, markdown(doc))
    common.log(f"wrote {out} in {doc['wall_s']:.0f} s")
    return doc


def markdown(doc: dict) -> str:
    """The table of results.md."""
    n = doc["flights_per_row"]
    lines = [f"Policy `{doc['policy']}`, scenario `{doc['scenario']}`, {doc['trials']} held-out "
             f"layouts (seed {doc['seed']}) x both signs of each offset = {n} flights per row, "
             "policy mean. Success, with 95 % Wilson intervals, and collision rates.", "",
             f"Command: `{doc['command']}`", "",
             "| start heading offset | world frame: success / collision | heading frame | "
             "heading frame, offset 0 in the arena turned by minus the offset | same outcome, "
             "heading vs turned arena |",
             "| --- | --- | --- | --- | --- |"]
    for deg, row in doc["rows"].items():
        cells = [f"{common.pct(row[v]['success_rate'], row[v]['success_ci95'])} / "
                 f"{common.pct(row[v]['collision_rate'])}" for v in VARIANTS]
        lines.append(f"| +-{deg} deg | " + " | ".join(cells) + f" | {row['same_outcome']} / {n} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog=f"python -m experiments.{NAME}", description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", required=True, help="run directory, policy folder or checkpoint")
    p.add_argument("--scenario", default="6x6", help="scenario of the held-out layouts (default 6x6)")
    p.add_argument("--trials", type=int, default=100, help="layouts per offset (default 100)")
    p.add_argument("--seed", type=int, default=0, help="seed of the layouts (default 0)")
    p.add_argument("--out", default=None,
                   help=f"output folder (default experiments/results/robustness/{NAME})")
    try:
        args = p.parse_args(argv)
    except SystemExit as e:
        return int(e.code or 0)
    from mjxnav.learn.checkpoint import CheckpointError, load_policy

    try:
        common.check_scenario(args.scenario)
        check_count(args.trials, "--trials", 1, common.MAX_TRIALS)
        check_count(args.seed, "--seed", 0)
        load_policy(args.policy)
    except (ValueError, CheckpointError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    run(args.policy, args.scenario, args.trials, args.seed, args.out, argv=argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
