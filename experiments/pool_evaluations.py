"""Evaluations of several seeds pooled per variant, each against a reference, on one layout set.

    python -m experiments.pool_evaluations --out DIR \\
        planner=runs/lidar_777 policy=runs/s0_777,runs/s1_777,runs/s2_777

Each argument is LABEL=FOLDER[,FOLDER...]: folders written by `python -m mjxnav.evaluate`, one
per seed (or per run) of the variant. Every run must have flown the same layouts (scenario,
trials, layout seed, start jitter: checked), so the runs differ only by who flew them. The first
argument is the reference.

Per variant: success, collisions and timeouts pooled over its runs, with the 95 % Wilson
interval, each run's own rates, and the mean over runs with its Student t interval (the
seed-level interval: a retrained seed is the replicate, and seeds that fly the same layouts
leave seed-to-seed variance out of the pooled one). Differences between variants with two or
more runs each are also given over runs, Welch's t interval
(`mjxnav.evaluation.stats.seed_difference_interval`). For every other variant, the pooled rates minus the
reference's and each run's success minus the reference's, with 95 % intervals
(`mjxnav.evaluate.difference_interval`, Newcombe's hybrid score interval). Two caveats, both
written into the table: the runs fly the same layouts, so the trials are paired, which the
interval ignores (conservative); and the runs of one variant share those layouts too, so its
pooled interval treats layout-to-layout variation as independent across seeds (the per-run
differences do not lean on that).

Writes pooled.md (the table) and pooled.json (every count, rate and interval, the settings of
each run and where it came from).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from mjxnav.io_safe import BadJSON, atomic_write, load_json

RATES = ("success", "collision", "timeout")


class PoolError(ValueError):
    """A bad argument or folders that cannot be pooled."""


def parse_spec(text: str) -> tuple[str, list[Path]]:
    """LABEL=FOLDER[,FOLDER...] -> (label, folders)."""
    label, sep, rest = text.partition("=")
    folders = [f for f in rest.split(",") if f]
    if not sep or not label or not folders:
        raise PoolError(f"each argument must be LABEL=FOLDER[,FOLDER...] (got {text!r})")
    return label, [Path(f) for f in folders]


def load_run(folder: Path, scenario: str) -> dict:
    """{folder, layouts, collision_prevention, counts} of one `mjxnav.evaluate` folder."""
    try:
        doc = load_json(folder / "results.json", finite=False)  # a summary may hold NaN
        result = doc["scenarios"][scenario]
        n = result["trials"]
        if type(n) is not int or not 1 <= n < 2**31:
            raise ValueError(f"trials must be a whole number >= 1 (got {n!r})")
        counts = {}
        for r in RATES:
            rate = result[f"{r}_rate"]
            if type(rate) not in (int, float) or not 0 <= rate <= 1:
                raise ValueError(f"{r}_rate must be a number in [0, 1] (got {rate!r})")
            counts[r] = round(rate * n)
            if abs(counts[r] - rate * n) > 1e-6 * n + 1e-9:
                raise ValueError(f"{r}_rate {rate!r} is no whole number of its {n} trials")
        if sum(counts.values()) != n:
            raise ValueError(f"the rates add up to {sum(counts.values())} of {n} trials")
        seed = doc["seed"]
        if type(seed) is not int or not 0 <= seed < 2**31:
            raise ValueError(f"seed must be in [0, 2**31) (got {seed!r})")
        layouts = (scenario, n, seed, doc.get("jitter_m", 0.0))
    except BadJSON as e:
        raise PoolError(f"{folder} is not an evaluation of scenario {scenario!r} (python -m "
                        f"mjxnav.evaluate): its results.json {e.reason}") from None
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
        raise PoolError(f"{folder} is not an evaluation of scenario {scenario!r} "
                        f"(python -m mjxnav.evaluate): {e}") from None
    return {"folder": str(folder), "who": doc.get("policy") or doc.get("planner"),
            "layouts": layouts, "collision_prevention": doc.get("collision_prevention"),
            "device": (doc.get("device") or {}).get("device_kind"), "trials": n,
            "counts": counts, "time_to_goal_s": result.get("time_to_goal_s")}


def pool(variants: dict[str, list[dict]]) -> dict:
    """Pooled rates per variant and every variant's differences from the first (reference)."""
    from mjxnav.evaluation.stats import (difference_interval, seed_difference_interval,
                                         seed_interval, wilson_interval)

    out, reference = {}, next(iter(variants))
    for label, runs in variants.items():
        n = sum(r["trials"] for r in runs)
        entry = {"runs": runs, "trials": n}
        for rate in RATES:
            k = sum(r["counts"][rate] for r in runs)
            entry[rate] = {"count": k, "rate": k / n, "ci95": list(wilson_interval(k, n))}
            per_run = [r["counts"][rate] / r["trials"] for r in runs]
            entry[rate]["seed_level"] = dict(zip(("mean", "low", "high"), seed_interval(per_run)))
        out[label] = entry
    ref = out[reference]
    for label, entry in out.items():
        if label == reference:
            continue
        entry["minus_reference"] = {
            rate: dict(zip(("difference", "low", "high"), difference_interval(
                entry[rate]["count"], entry["trials"], ref[rate]["count"], ref["trials"])))
            for rate in RATES}
        runs_of = lambda e, rate: [r["counts"][rate] / r["trials"] for r in e["runs"]]  # noqa: E731
        if len(entry["runs"]) >= 2 and len(ref["runs"]) >= 2:
            entry["seed_level_minus_reference"] = {
                rate: dict(zip(("difference", "low", "high"), seed_difference_interval(
                    runs_of(entry, rate), runs_of(ref, rate)))) for rate in RATES}
        entry["per_run_success_minus_reference"] = [
            dict(zip(("difference", "low", "high"), difference_interval(
                r["counts"]["success"], r["trials"], ref["success"]["count"], ref["trials"])))
            for r in entry["runs"]]
    return {"reference": reference, "variants": out}


def _pct(x: float) -> str:
    return f"{100 * x:.2f} %"


def _diff(d: dict) -> str:
    return f"{100 * d['difference']:+.2f} [{100 * d['low']:+.2f}, {100 * d['high']:+.2f}]"


def markdown(summary: dict, layouts: tuple) -> str:
    scenario, trials, seed, jitter = layouts
    ref = summary["reference"]
    lines = [f"`{scenario}` layouts: {trials} per run (layout seed {seed}, start jitter "
             f"{jitter} m); reference: **{ref}**. Pooled over each variant's runs; differences "
             "are the variant minus the reference with 95 % Newcombe intervals (paired trials "
             "treated as independent: conservative; a variant's runs share the layouts, so its "
             "pooled interval counts layouts once per run).", "",
             "| variant | runs | success (pooled) [95 % CI] | per run | success over seeds "
             "[95 % t] | collision | timeout | time to goal s | success - ref | collision - ref "
             "| timeout - ref | success - ref over seeds [95 % Welch] | per run success - ref |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for label, v in summary["variants"].items():
        lo, hi = v["success"]["ci95"]
        per_run = " / ".join(f"{100 * r['counts']['success'] / r['trials']:.2f}"
                             for r in v["runs"])
        times = [r["time_to_goal_s"] for r in v["runs"] if r["time_to_goal_s"] is not None]
        time = f"{sum(times) / len(times):.2f}" if times else "-"
        sl = v["success"]["seed_level"]
        over_seeds = (f"{100 * sl['mean']:.2f} [{100 * sl['low']:.1f}, {100 * sl['high']:.1f}]"
                      if len(v["runs"]) >= 2 else "(one run)")
        if "minus_reference" in v:
            m = v["minus_reference"]
            seed_diff = v.get("seed_level_minus_reference", {}).get("success")
            diffs = [_diff(m["success"]), _diff(m["collision"]), _diff(m["timeout"]),
                     _diff(seed_diff) if seed_diff else "(needs >= 2 runs a side)",
                     "; ".join(_diff(d) for d in v["per_run_success_minus_reference"])]
        else:
            diffs = ["(reference)", "", "", "", ""]
        lines.append(f"| {label} | {len(v['runs'])} | {_pct(v['success']['rate'])} "
                     f"[{100 * lo:.1f}, {100 * hi:.1f}] | {per_run} | {over_seeds} | "
                     f"{_pct(v['collision']['rate'])} | {_pct(v['timeout']['rate'])} | {time} | "
                     + " | ".join(diffs) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.pool_evaluations",
                                description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="folder of pooled.{md,json}")
    p.add_argument("--scenario", default="random", help="scenario of the results (default random)")
    p.add_argument("specs", nargs="+", metavar="LABEL=FOLDER[,FOLDER...]")
    args = p.parse_args(argv)
    try:
        if len(args.specs) < 2:
            raise PoolError("give a reference and at least one variant to compare with it")
        variants: dict[str, list[dict]] = {}
        for spec in args.specs:
            label, folders = parse_spec(spec)
            if label in variants:
                raise PoolError(f"variant {label!r} is given twice; list its folders after one "
                                "'=', separated by commas")
            variants[label] = [load_run(f, args.scenario) for f in folders]
        layouts = {r["layouts"] for runs in variants.values() for r in runs}
        if len(layouts) != 1:
            raise PoolError("the runs flew different layouts (scenario, trials, seed, jitter): "
                            f"{sorted(layouts)}")
    except PoolError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    summary = pool(variants)
    (layout,) = layouts
    out = Path(args.out)
    text = markdown(summary, layout)
    atomic_write(out / "pooled.md", text.encode())
    atomic_write(out / "pooled.json", json.dumps(
        {"layouts": dict(zip(("scenario", "trials", "seed", "jitter_m"), layout)), **summary,
         "argv": ["python -m experiments.pool_evaluations", *(argv or sys.argv[1:])]},
        indent=1).encode())
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
