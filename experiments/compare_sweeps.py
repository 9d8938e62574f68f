"""Side-by-side table and curves of sweep members run as separate programs.

`mjxnav.sweep` compares members of one vmapped program; settings that change the program's
shape (the reward's distance mode, a privileged critic, the observation's scales, network
sizes) need one sweep each. This puts them side by side, pooling the seeds of each variant:

    python -m experiments.compare_sweeps --out DIR \\
        base=runs/base_s0:k_clear=-0.1-seed0 base=runs/base_s1 path_priv=runs/path_priv

Each argument is VARIANT=SWEEP_DIR[:MEMBER]; without MEMBER every member of the sweep joins the
variant. Every member must have been evaluated on the same held-out layouts (scenario, trials,
seed: checked from each sweep's config.json). Writes `comparison.md` (success with the pooled
95 % Wilson interval over all trials of the variant, per seed, collisions, timeouts, failure
classes), `comparison.json` (the same numbers and where each came from) and `comparison.png`
(held-out success and collisions at every periodic evaluation, one line per member).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

CLASSES = ("collision_gap_end", "collision_wall", "collision_cylinder", "timeout_before_gap",
           "timeout_gap_unseen", "timeout_after_gap", "reached_then_left")
"""Failure classes shown in the table (`mjxnav.evaluate.FAILURE_CLASSES` that occur in random
layouts; the others are in comparison.json when present)."""


class CompareError(ValueError):
    """A bad argument or a sweep folder that cannot be compared."""


def parse_spec(text: str) -> tuple[str, Path, str | None]:
    """VARIANT=SWEEP_DIR[:MEMBER] -> (variant, folder, member or None)."""
    variant, sep, rest = text.partition("=")
    if not sep or not variant or not rest:
        raise CompareError(f"each argument must be VARIANT=SWEEP_DIR[:MEMBER] (got {text!r})")
    folder, _, member = rest.partition(":")
    return variant, Path(folder), member or None


def load_members(folder: Path, member: str | None) -> list[dict]:
    """[{name, result, curves_index, curves, eval}] of the chosen members of a finished sweep."""
    try:
        results = json.loads((folder / "results.json").read_text())
        curves = json.loads((folder / "curves.json").read_text())
        config = json.loads((folder / "config.json").read_text())["config"]
    except (OSError, ValueError, KeyError) as e:
        raise CompareError(f"{folder} is not a finished sweep (results.json, curves.json, "
                           f"config.json): {e}") from None
    names = [member] if member else list(results["members"])
    missing = [n for n in names if n not in results["members"]]
    if missing:
        raise CompareError(f"{folder} has no member {missing[0]!r} (it has "
                           f"{', '.join(results['members'])})")
    held_out = (config["eval_scenario"], config["eval_trials"], config["eval_seed"])
    return [{"name": n, "folder": str(folder), "result": results["members"][n],
             "curve": curves["members"].index(n), "curves": curves, "held_out": held_out}
            for n in names]


def summarize(variants: dict[str, list[dict]]) -> dict:
    """Per variant: pooled success and interval, per-member rates, mean failure classes."""
    from mjxnav.evaluation.stats import wilson_interval

    out = {}
    for variant, members in variants.items():
        trials = [m["result"]["distinct_trials"] for m in members]
        wins = [round(m["result"]["success_rate"] * t) for m, t in zip(members, trials)]
        lo, hi = wilson_interval(sum(wins), sum(trials))
        mean = lambda key: float(np.mean([m["result"].get(key, np.nan) for m in members]))  # noqa: E731
        classes = sorted({k for m in members for k in m["result"]
                          if k.startswith("failure/") and k.endswith("_rate")})
        out[variant] = {
            "members": [{"folder": m["folder"], "name": m["name"],
                         "success_rate": m["result"]["success_rate"]} for m in members],
            "trials": sum(trials), "success_rate": sum(wins) / sum(trials), "success_ci95": [lo, hi],
            "collision_rate": mean("collision_rate"), "timeout_rate": mean("timeout_rate"),
            "mean_speed_mps": mean("mean_speed_mps"),
            "failure_rates": {k[len("failure/"):-len("_rate")]: mean(k) for k in classes},
        }
    return out


def markdown(summary: dict, held_out) -> str:
    scenario, trials, seed = held_out
    head = ["variant", "seeds", "success (pooled)", "per seed", "95 % CI", "collision", "timeout",
            *CLASSES, "mean speed m/s"]
    lines = [f"Held-out `{scenario}` layouts: {trials} per member (seed {seed}), policy mean; "
             "rates of all trials, failure classes as shares of all trials (means over seeds).", "",
             "| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for variant, s in summary.items():
        lo, hi = s["success_ci95"]
        row = [variant, str(len(s["members"])), f"{100 * s['success_rate']:.1f} %",
               " / ".join(f"{100 * m['success_rate']:.1f}" for m in s["members"]),
               f"[{100 * lo:.0f}, {100 * hi:.0f}]", f"{100 * s['collision_rate']:.1f} %",
               f"{100 * s['timeout_rate']:.1f} %",
               *(f"{100 * s['failure_rates'].get(c, 0.0):.1f}" for c in CLASSES),
               f"{s['mean_speed_mps']:.2f}"]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def figure(variants: dict[str, list[dict]], path: Path) -> Path:
    from mjxnav.viz import plots

    fig = plots.new_figure(11.0, 4.2)
    axes = fig.subplots(1, 2)
    for i, (variant, members) in enumerate(variants.items()):
        for j, m in enumerate(members):
            ev = m["curves"]["eval"]
            steps = np.asarray(ev["env_steps"]) / 1e6
            for key, ax in zip(("success", "collision"), axes):
                ax.plot(steps, np.asarray(ev[key])[:, m["curve"]] * 100, "-o", ms=3, color=f"C{i % 10}",
                        alpha=0.8, label=variant if j == 0 else None)
    for key, ax in zip(("success", "collision"), axes):
        ax.set_xlabel("env steps per member (M)")
        ax.set_ylabel(f"held-out {key} (%)")
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("one line per member (seed), colored by variant", fontsize=9)
    return plots.save(fig, path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.compare_sweeps",
                                description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="folder of comparison.{md,json,png}")
    p.add_argument("specs", nargs="+", metavar="VARIANT=SWEEP_DIR[:MEMBER]")
    args = p.parse_args(argv)
    try:
        variants: dict[str, list[dict]] = {}
        for spec in args.specs:
            variant, folder, member = parse_spec(spec)
            variants.setdefault(variant, []).extend(load_members(folder, member))
        held_out = {m["held_out"] for ms in variants.values() for m in ms}
        if len(held_out) != 1:
            raise CompareError("the members were evaluated on different held-out layouts "
                               f"(scenario, trials, seed): {sorted(held_out)}")
    except CompareError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(variants)
    (held,) = held_out
    (out / "comparison.md").write_text(markdown(summary, held))
    (out / "comparison.json").write_text(json.dumps(
        {"held_out": dict(zip(("scenario", "trials", "seed"), held)), "variants": summary,
         "argv": ["python -m experiments.compare_sweeps", *(argv or sys.argv[1:])]}, indent=1))
    figure(variants, out / "comparison.png")
    print(markdown(summary, held))
    return 0


if __name__ == "__main__":
    sys.exit(main())
