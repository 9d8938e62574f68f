"""Robustness sweeps of several policies side by side: a nominal policy against a randomized one.

    python -m experiments.compare_robustness --out DIR \\
        nominal=runs/rob/nominal randomized=runs/rob/randomized

Each argument is LABEL=FOLDER, a folder written by `python -m experiments.robustness`. Every
sweep must have flown the same held-out layouts (scenario, trials per point, seed: checked),
so a point differs between policies only by the policy. The points that every sweep has are
compared (nominal, the moderate grid, and each perturbation's magnitudes).

The first argument is the reference. For every other policy and point, the success rate minus
the reference's, with a 95 % interval (`mjxnav.evaluate.difference_interval`: Newcombe's
hybrid score interval; the trials are paired, which it ignores, so it is conservative), and
per policy the drop from its nominal success to the moderate grid, with the same interval.

Writes comparison.md (the tables), comparison.json (every rate, count and interval, and where
each sweep came from) and comparison.png (success against magnitude per perturbation, one
line per policy, the nominal point at magnitude 0).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from experiments import common


class CompareError(ValueError):
    """A bad argument or a folder that is not a robustness sweep."""


def load_sweep(spec: str) -> tuple[str, Path, dict]:
    """LABEL=FOLDER -> (label, folder, its results.json)."""
    label, sep, folder = spec.partition("=")
    if not sep or not label or not folder:
        raise CompareError(f"each argument must be LABEL=FOLDER (got {spec!r})")
    path = Path(folder) / "results.json"
    try:
        doc = json.loads(path.read_text())
        doc["summaries"]["nominal"], doc["summaries"]["moderate"], doc["sweep"]  # noqa: B018
        doc["trials_per_point"], doc["scenario"], doc["seed"]  # noqa: B018
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise CompareError(f"{folder} is not a robustness sweep "
                           f"(python -m experiments.robustness): {e}") from None
    return label, Path(folder), doc


def _count(summary: dict, key: str = "success") -> tuple[int, int]:
    n = int(summary["trials"])
    return int(round(summary[f"{key}_rate"] * n)), n


def common_points(docs: list[dict]) -> list[tuple[str, str, float | None]]:
    """[(label, family, magnitude)] of the points every sweep has: nominal, moderate, then each
    perturbation's magnitudes, in the order of `experiments.robustness.SWEEP`."""
    from experiments.robustness import SWEEP

    out = [("nominal", "nominal", None), ("moderate", "moderate", None)]
    order = {name: i for i, name in enumerate(SWEEP)}  # results.json keeps its keys sorted
    for name, values in sorted(docs[0]["sweep"].items(), key=lambda kv: order.get(kv[0], len(order))):
        for v in values:
            label = f"{name}={v:g}"
            if all(label in d["summaries"] for d in docs):
                out.append((label, name, float(v)))
    return [p for p in out if all(p[0] in d["summaries"] for d in docs)]


def compare(sweeps: list[tuple[str, Path, dict]]) -> dict:
    """The comparison.json document of `sweeps` [(label, folder, results.json)], the first the
    reference."""
    from mjxnav.evaluation.stats import difference_interval, wilson_interval

    docs = [d for *_, d in sweeps]
    held = {(d["scenario"], d["trials_per_point"], d["seed"]) for d in docs}
    if len(held) != 1:
        raise CompareError("the sweeps flew different held-out layouts (scenario, trials per "
                           f"point, seed): {sorted(held)}")
    if len({label for label, *_ in sweeps}) != len(sweeps):
        raise CompareError(f"labels must differ (got {', '.join(label for label, *_ in sweeps)})")
    pts = common_points(docs)
    ref_label = sweeps[0][0]
    points = []
    for label, family, magnitude in pts:
        row = {"point": label, "family": family, "magnitude": magnitude, "policies": {}}
        k_ref, n_ref = _count(docs[0]["summaries"][label])
        for name, _folder, doc in sweeps:
            s = doc["summaries"][label]
            k, n = _count(s)
            entry = {"successes": k, "trials": n, "success_rate": k / n,
                     "success_ci95": list(wilson_interval(k, n)),
                     "collision_rate": s["collision_rate"], "timeout_rate": s["timeout_rate"]}
            if name != ref_label:
                d, lo, hi = difference_interval(k, n, k_ref, n_ref)
                entry["minus_reference"] = {"difference": d, "ci95": [lo, hi]}
            row["policies"][name] = entry
        points.append(row)
    drops = {}
    for name, _folder, doc in sweeps:
        kn, nn = _count(doc["summaries"]["nominal"])
        km, nm = _count(doc["summaries"]["moderate"])
        d, lo, hi = difference_interval(kn, nn, km, nm)
        drops[name] = {"nominal": kn / nn, "moderate": km / nm, "drop": d, "ci95": [lo, hi]}
    (scenario, trials, seed), = held
    return {"reference": ref_label, "scenario": scenario, "trials_per_point": trials,
            "seed": seed, "moderate": docs[0].get("moderate"), "units": docs[0].get("units", {}),
            "sweeps": {name: {"folder": str(folder), "policy": doc.get("policy"),
                              "command": doc.get("command")} for name, folder, doc in sweeps},
            "moderate_drop": drops, "points": points}


def _diff(entry: dict) -> str:
    m = entry.get("minus_reference")
    if m is None:
        return ""
    lo, hi = m["ci95"]
    return f"{100 * m['difference']:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]"


def markdown(doc: dict) -> str:
    """The tables of comparison.md."""
    names = list(doc["sweeps"])
    others = names[1:]
    lines = [f"Scenario `{doc['scenario']}`, {doc['trials_per_point']} trials per point (the same "
             f"held-out layouts and draws for every policy, seed {doc['seed']}), policy mean; "
             f"success with 95 % Wilson intervals, differences against `{doc['reference']}` in "
             "points with 95 % Newcombe intervals (conservative: the pairing is ignored).", "",
             "| policy | sweep | nominal | moderate grid | drop, points [95 % CI] |",
             "| --- | --- | --- | --- | --- |"]
    for name in names:
        d = doc["moderate_drop"][name]
        lo, hi = d["ci95"]
        lines.append(f"| {name} | `{doc['sweeps'][name]['folder']}` | {100 * d['nominal']:.1f} % | "
                     f"{100 * d['moderate']:.1f} % | {100 * d['drop']:.1f} [{100 * lo:.1f}, "
                     f"{100 * hi:.1f}] |")
    head = " | ".join(names + [f"{o} - {doc['reference']}" for o in others])
    lines += ["", f"| point | {head} |", "| --- |" + " --- |" * (len(names) + len(others))]
    for row in doc["points"]:
        p = row["policies"]
        cells = [common.pct(p[n]["success_rate"], p[n]["success_ci95"]) for n in names]
        cells += [_diff(p[o]) for o in others]
        unit = doc["units"].get(row["family"], "")
        label = row["point"] + (f" ({unit})" if unit and row["magnitude"] is not None else "")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def figure(doc: dict, path: Path) -> Path:
    """comparison.png: success against magnitude per perturbation, one line per policy."""
    from mjxnav.viz import plots

    families = list(dict.fromkeys(r["family"] for r in doc["points"] if r["magnitude"] is not None))
    names = list(doc["sweeps"])
    nominal = next(r for r in doc["points"] if r["point"] == "nominal")
    cols = min(6, max(1, len(families)))
    rows = max(1, -(-len(families) // cols))
    fig = plots.new_figure(max(5.5, 2.6 * cols), 2.3 * rows + 0.6)
    axes = np.atleast_1d(fig.subplots(rows, cols, squeeze=False)).ravel()
    colors = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")
    for ax, fam in zip(axes, families):
        pairs = sorted([(0.0, nominal)] + [(r["magnitude"], r) for r in doc["points"]
                                           if r["family"] == fam], key=lambda pair: pair[0])
        xs, pts = [x for x, _ in pairs], [r for _, r in pairs]
        for i, name in enumerate(names):
            e = [r["policies"][name] for r in pts]
            y = np.array([100 * x["success_rate"] for x in e])
            lo = np.array([100 * x["success_ci95"][0] for x in e])
            hi = np.array([100 * x["success_ci95"][1] for x in e])
            ax.errorbar(xs, y, yerr=[y - lo, hi - y], fmt="o-", ms=3, capsize=2,
                        color=colors[i % len(colors)], label=name)
        ax.set_ylim(-3, 103)
        ax.set_title(fam, fontsize=9)
        ax.set_xlabel(doc["units"].get(fam, ""), fontsize=7)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    for ax in axes[len(families):]:
        ax.set_visible(False)
    if families:
        axes[0].legend(fontsize=7)
    drops = ", ".join(f"{n} {100 * d['nominal']:.0f} -> {100 * d['moderate']:.0f} %"
                      for n, d in doc["moderate_drop"].items())
    fig.suptitle(f"success % vs magnitude on {doc['scenario']} ({doc['trials_per_point']} trials "
                 f"per point, 95 % Wilson)\nnominal -> moderate grid: {drops}", fontsize=9)
    return plots.save(fig, path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.compare_robustness",
                                description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="folder of comparison.{md,json,png}")
    p.add_argument("--no-figures", action="store_true", help="skip comparison.png")
    p.add_argument("specs", nargs="+", metavar="LABEL=FOLDER")
    try:
        args = p.parse_args(argv)
    except SystemExit as e:
        return int(e.code or 0)
    try:
        if len(args.specs) < 2:
            raise CompareError(f"give at least two LABEL=FOLDER sweeps (got {len(args.specs)})")
        doc = compare([load_sweep(s) for s in args.specs])
    except CompareError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    doc["command"] = " ".join(["python -m experiments.compare_robustness",
                               *(sys.argv[1:] if argv is None else argv)])
    from mjxnav.learn.checkpoint import atomic_write, atomic_write_json, jsonable

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    text = markdown(doc)
    atomic_write_json(out / "comparison.json", jsonable(doc))
    atomic_write(out / "comparison.md", (text.rstrip() + "\n").encode())
    if not args.no_figures:
        figure(doc, out / "comparison.png")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
