"""Tune a reference planner's parameters on one scenario, on layouts kept for tuning.

    python -m experiments.tune_planner --planner lidar --scenario narrow --seed 100 --trials 100 \\
        --grid margin_m=0.03,0.1 --grid follow_standoff_m=0.6,0.9 --out runs/tune/narrow

Every point of the grid (the product of the `--grid FIELD=V1,V2,...` lists; `--set
FIELD=VALUE` fixes a field for all of them) flies the same `--trials` layouts of `--scenario`
drawn from `--seed` (the harness of `mjxnav.evaluate`: policy mean, rigid backend by default).
The points are ranked by success, then by fewer collisions, and the best one's fields are
printed as `--planner-set` options for `mjxnav.evaluate`, which reports it on *other* layouts
(another `--seed`): a planner tuned and reported on the same layouts would flatter it, as a
policy would.

DIR receives `tuning.json` (every point's fields and rates with 95 % Wilson intervals, the
ranking, the command, versions and device) and `tuning.md`, rewritten atomically after each
point, so a stopped tuning keeps what it measured; a rerun with the same arguments skips the
points DIR already holds. Each point compiles its own program (the planner's fields are
static), about half a minute on a 2-core CPU. Bad input prints one line and exits with
status 2.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

from mjxnav import scenarios as registry
from mjxnav.config import ArenaConfig, EnvConfig
from mjxnav.errors import check_count, check_seed
from mjxnav.evaluation import check_trials_fit, planners_dynamic
from mjxnav.evaluation.report import evaluate
from mjxnav.io_safe import load_json
from mjxnav.learn.checkpoint import (
    atomic_write,
    atomic_write_json,
    device_info,
    versions,
)
from mjxnav.task.env import NavEnv

RATES = ("success", "collision", "timeout")


def parse_grid(planner: str, specs, fixed) -> tuple[dict, list[dict]]:
    """(the fixed fields, the grid's points) of `--set` and `--grid` specs; each point a
    {field: value} with the fixed fields in it. One-line ValueErrors."""
    base = planners_dynamic.parse_overrides(planner, fixed, "--set ")
    axes = {}
    for spec in specs:
        field, sep, text = spec.partition("=")
        values = [v.strip() for v in text.split(",") if v.strip()]
        if not sep or not values:
            raise ValueError(f"--grid must be FIELD=V1,V2,... (got {spec!r})")
        parsed = [planners_dynamic.parse_overrides(planner, [f"{field.strip()}={v}"], "--grid ")
                  for v in values]
        name = next(iter(parsed[0]))
        if name in axes or name in base:
            raise ValueError(f"--grid {name} is given twice (or also in --set)")
        axes[name] = [p[name] for p in parsed]
    points = [{**base, **dict(zip(axes, combo))} for combo in itertools.product(*axes.values())]
    return base, points


def _key(point: dict) -> str:
    return json.dumps(point, sort_keys=True)


def rank(points: list[dict]) -> list[dict]:
    """Points sorted best first: higher success, then fewer collisions, then fewer timeouts."""
    return sorted(points, key=lambda p: (-p["success_rate"], p["collision_rate"], p["timeout_rate"]))


def markdown(record: dict) -> str:
    fields = record["grid_fields"]
    lines = [f"# Tuning the {record['planner']} planner on `{record['scenario']}`", "",
             (f"{record['trials']} layouts of seed {record['seed']} per point, "
             f"{record['backend']} backend, {record['max_cylinders']} cylinder slots; "
             f"fixed: {record['fixed'] or 'none'}. `{record['command']}`"), "",
             "| rank | " + " | ".join(fields) + " | success [95 % CI] | collision | timeout |",
             "| --- | " + " | ".join("---" for _ in fields) + " | --- | --- | --- |"]
    for i, p in enumerate(record["ranking"], 1):
        lo, hi = p["success_ci95"]
        lines.append(f"| {i} | " + " | ".join(f"{p['fields'][f]:g}" for f in fields)
                     + f" | {100 * p['success_rate']:.1f} % [{100 * lo:.0f}, {100 * hi:.0f}]"
                     f" | {100 * p['collision_rate']:.1f} % | {100 * p['timeout_rate']:.1f} % |")
    if record["ranking"]:
        lines += ["", "Best: " + record["best_flags"]]
    return "\n".join(lines) + "\n"


def _write(out: Path, record: dict) -> None:
    """Rank `record`'s points, name the best one and write tuning.json and tuning.md (atomically)."""
    ranking = rank(record["points"])
    best = ranking[0]["fields"]
    record.update(ranking=ranking, best=best,
                  best_flags=" ".join(f"--planner-set {k}={v:g}" for k, v in best.items()))
    atomic_write_json(out / "tuning.json", record)
    atomic_write(out / "tuning.md", markdown(record).encode())


def _parse(argv):
    p = argparse.ArgumentParser(prog="python -m experiments.tune_planner",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--planner", required=True, choices=tuple(planners_dynamic.PLANNERS))
    p.add_argument("--scenario", required=True, help="one scenario name")
    p.add_argument("--grid", action="append", default=[], metavar="FIELD=V1,V2,...")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    p.add_argument("--trials", type=int, default=100)
    p.add_argument("--seed", type=int, default=100, help="seed of the tuning layouts")
    p.add_argument("--backend", choices=("mjx", "rigid"), default="rigid")
    p.add_argument("--max-cylinders", type=int, default=None, metavar="N",
                   help="cylinder slots (ArenaConfig.max_cylinders; default 8)")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    if not registry.is_registered(args.scenario):
        raise ValueError(f"--scenario must be one of {', '.join(registry.names())} "
                         f"(got {args.scenario!r})")
    check_count(args.trials, "--trials")
    check_seed(args.seed)
    if args.max_cylinders is not None:
        check_count(args.max_cylinders, "--max-cylinders")
    if not args.grid:
        raise ValueError("--grid must be given at least once (FIELD=V1,V2,...)")
    args.fixed, args.points = parse_grid(args.planner, args.grid, args.set)
    return args


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = _parse(argv)
        arena = ArenaConfig() if args.max_cylinders is None else ArenaConfig(
            max_cylinders=args.max_cylinders)
        env = NavEnv(EnvConfig(backend=args.backend, arena=arena))
        check_trials_fit(env, args.trials, f"--trials {args.trials}")
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        done = {}
        if (out / "tuning.json").exists():
            old = load_json(out / "tuning.json")
            same = all(old.get(k) == v for k, v in (
                ("planner", args.planner), ("scenario", args.scenario), ("trials", args.trials),
                ("seed", args.seed), ("backend", args.backend),
                ("max_cylinders", arena.max_cylinders)))
            if not same:
                raise ValueError(f"--out {out} holds a tuning of other settings: choose another folder")
            done = {_key(p["fields"]): p for p in old["points"]}
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except SystemExit as e:
        return int(e.code or 0)

    grid_fields = [f for f in args.points[0] if f not in args.fixed]
    record = {"planner": args.planner, "scenario": args.scenario, "trials": args.trials,
              "seed": args.seed, "backend": args.backend, "max_cylinders": arena.max_cylinders,
              "fixed": args.fixed, "grid_fields": grid_fields,
              "command": "python -m experiments.tune_planner " + " ".join(argv),
              "versions": versions(), "device": device_info(), "points": list(done.values())}
    for i, point in enumerate(args.points, 1):
        if _key(point) in done:
            continue
        t0 = time.perf_counter()
        planner = planners_dynamic.make(args.planner, env.config, **point)
        summary = evaluate(planner, [args.scenario], args.trials, args.seed, True, env=env)[0][
            args.scenario]
        entry = {"fields": point, "wall_s": round(time.perf_counter() - t0, 1),
                 **{f"{r}_rate": summary[f"{r}_rate"] for r in RATES},
                 **{f"{r}_ci95": summary[f"{r}_ci95"] for r in RATES},
                 "time_to_goal_s": summary["time_to_goal_s"]}
        record["points"].append(entry)
        _write(out, record)
        print(f"[{i}/{len(args.points)}] {point}: success {100 * entry['success_rate']:.1f} %, "
              f"collision {100 * entry['collision_rate']:.1f} % ({entry['wall_s']} s)", flush=True)
    _write(out, record)
    print(markdown(record))
    return 0


if __name__ == "__main__":
    sys.exit(main())
