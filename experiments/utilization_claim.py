"""The paper's claim, tested: higher LiDAR utilization in training goes with better generalization.

    python -m experiments.utilization_claim --ablation experiments/results/wall_size_ablation/full

The paper (Section 4.2, Figure 8) concludes that the smaller arenas, where more of the 417
beams return within the 5 m range during training, give the policies that fly the randomized
environment best. This reads a wall-size ablation's results.json (`experiments.wall_size_ablation`)
and puts, for every trained policy (arena x seed):

- its **training utilization**: `episode/lidar_utilization` of its training episodes (the
  stochastic policy over all of training, chunks weighted by their episode counts), the
  quantity of the paper's Figure 8;
- its **generalization**: its success on the held-out random layouts (Figure 10's environment).

Two tests, both on these numbers alone:

1. **Rank correlation over policies**: Spearman's rho between training utilization and
   random-layout success over all policies, with a two-sided permutation p-value (the
   successes shuffled over the policies, `PERMUTATIONS` draws, seeded), over all arenas and
   over the enclosed ones (the open arena has no walls, so its utilization is near zero by
   construction);
2. **The ordering of the arenas**: for each pair of arenas adjacent in training utilization,
   the difference of their pooled random-layout success (seeds x trials) with the 95 %
   Newcombe interval (`mjxnav.evaluate.difference_interval`): the claim predicts the
   higher-utilization arena to be ahead.

The verdict: "supported" when rho > 0 with p < 0.05 and every adjacent pair is ordered as the
claim predicts with an interval that excludes 0; "contradicted" when rho < 0 with p < 0.05;
otherwise "not resolved". Seeds are few (3 per arena in the committed run), so rho rests on 12
policies whose utilization is set mostly by the arena: the per-arena table is printed beside it.

Writes results.json, results.md and claim.png (success against utilization, one point per
policy) under `--out` (default: the ablation folder's `utilization_claim/`).
"""

from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path

import numpy as np

from experiments import common, lidar_utilization

NAME = "utilization_claim"
PERMUTATIONS = 100_000
PERMUTATION_SEED = 0
ALPHA = 0.05


def spearman(x, y) -> float:
    """Spearman's rank correlation (average ranks for ties); nan if either is constant."""
    rx, ry = _ranks(np.asarray(x, float)), _ranks(np.asarray(y, float))
    if rx.std() == 0 or ry.std() == 0:
        return float("nan")
    return float(np.corrcoef(rx, ry)[0, 1])


def _ranks(v: np.ndarray) -> np.ndarray:
    order = np.argsort(v, kind="mergesort")
    ranks = np.empty(len(v), float)
    ranks[order] = np.arange(len(v), dtype=float)
    for value in np.unique(v):  # ties share their mean rank
        tie = v == value
        ranks[tie] = ranks[tie].mean()
    return ranks


def permutation_p(x, y, draws: int = PERMUTATIONS, seed: int = PERMUTATION_SEED) -> float:
    """Two-sided p-value of Spearman's rho under random pairings of x and y: the share of
    shuffles whose |rho| reaches the observed one (the observed pairing counted, so p > 0)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    observed = abs(spearman(x, y))
    if not np.isfinite(observed):
        return float("nan")
    rx, ry = _ranks(x), _ranks(y)
    rng = np.random.default_rng(seed)
    perms = rng.permuted(np.broadcast_to(ry, (draws, len(ry))), axis=1)
    rxc = rx - rx.mean()
    pc = perms - perms.mean(axis=1, keepdims=True)
    rho = (pc @ rxc) / (np.sqrt((pc ** 2).sum(axis=1)) * np.sqrt((rxc ** 2).sum()))
    return float((1 + np.sum(np.abs(rho) >= observed - 1e-12)) / (draws + 1))


def training_utilization(history: dict) -> list[float]:
    """Per seed: the episode-weighted mean of `episode/lidar_utilization` over all of training."""
    util = np.asarray(history["episode/lidar_utilization"], float)  # (C, S)
    weights = np.maximum(np.asarray(history["episode/count"], float), 0)
    return ((util * weights).sum(axis=0) / np.maximum(weights.sum(axis=0), 1e-9)).tolist()


def policies_table(ablation: dict) -> list[dict]:
    """One row per trained policy: arena, seed, training utilization, random-layout success."""
    rows = []
    for arena in ablation["train_arenas"]:
        hist = ablation["training"][arena]["history"]
        util = training_utilization(hist)
        random = ablation["results"][arena]["random"]
        own = ablation["results"][arena][arena]
        for i, seed in enumerate(ablation["seeds"]):
            rows.append({"arena": arena, "seed": seed, "train_utilization": util[i],
                         "own_arena_utilization": own["lidar_utilization_seeds"][i],
                         "random_success": random["success_rate_seeds"][i],
                         "random_trials": random["trials_per_seed"]})
    return rows


def correlation(rows: list[dict]) -> dict:
    x = [r["train_utilization"] for r in rows]
    y = [r["random_success"] for r in rows]
    return {"policies": len(rows), "spearman_rho": spearman(x, y), "p_value": permutation_p(x, y),
            "permutations": PERMUTATIONS}


def arena_ordering(ablation: dict, rows: list[dict]) -> list[dict]:
    """Adjacent arenas by mean training utilization (highest first) and the success difference."""
    from mjxnav.evaluation.stats import difference_interval

    arenas = sorted(ablation["train_arenas"], key=lambda a: -np.mean(
        [r["train_utilization"] for r in rows if r["arena"] == a]))
    pairs = []
    for hi, lo in itertools.pairwise(arenas):
        a, b = ablation["results"][hi]["random"], ablation["results"][lo]["random"]
        n_a, n_b = a["trials_per_seed"] * a["seeds"], b["trials_per_seed"] * b["seeds"]
        k_a, k_b = round(a["success_rate"] * n_a), round(b["success_rate"] * n_b)
        diff, low, high = difference_interval(k_a, n_a, k_b, n_b)
        pairs.append({"higher_utilization": hi, "lower_utilization": lo, "success_difference": diff,
                      "ci95": [low, high], "as_claimed": bool(low > 0), "against_claim": bool(high < 0)})
    return pairs


def verdict(corr: dict, pairs: list[dict]) -> str:
    rho, p = corr["spearman_rho"], corr["p_value"]
    if rho > 0 and p < ALPHA and all(pair["as_claimed"] for pair in pairs):
        return "supported"
    if rho < 0 and p < ALPHA:
        return "contradicted"
    return "not resolved"


def analyse(ablation: dict) -> dict:
    rows = policies_table(ablation)
    enclosed = [r for r in rows if r["arena"] != "open"]
    corr_all, corr_enclosed = correlation(rows), correlation(enclosed)
    pairs = arena_ordering(ablation, rows)
    arenas = {}
    for arena in ablation["train_arenas"]:
        mine = [r for r in rows if r["arena"] == arena]
        s = ablation["results"][arena]["random"]
        pooled = lidar_utilization.training_statistics(ablation["training"][arena]["history"])["mean"]
        arenas[arena] = {"train_utilization": pooled,
                         "train_utilization_seeds": [r["train_utilization"] for r in mine],
                         "random_success": s["success_rate"], "random_success_ci95": s["success_ci95"],
                         "random_success_seeds": s["success_rate_seeds"]}
    return {"policies": rows, "arenas": arenas, "correlation_all": corr_all,
            "correlation_enclosed": corr_enclosed, "ordering": pairs,
            "verdict_all": verdict(corr_all, pairs),
            "verdict_enclosed": verdict(corr_enclosed, [p for p in pairs if "open" not in
                                                        (p["higher_utilization"], p["lower_utilization"])])}


def tables(doc: dict) -> str:
    a = doc["analysis"]
    lines = ["# Does higher LiDAR utilization in training go with better generalization?", "",
             (f"From `{doc['ablation']}` ({doc['budget']} budget, seeds {', '.join(map(str, doc['seeds']))}; "
              f"{doc['random_trials']} held-out random layouts per policy)."), "",
             "| trained in | training utilization, pooled (per seed) | random-layout success [95 % CI] (per seed) |",
             "| --- | --- | --- |"]
    for arena, e in a["arenas"].items():
        lines.append(f"| {arena} | {100 * e['train_utilization']:.0f} % "
                     f"({', '.join(f'{100 * v:.0f}' for v in e['train_utilization_seeds'])}) | "
                     f"{common.pct(e['random_success'], e['random_success_ci95'])} "
                     f"({', '.join(f'{100 * v:.0f}' for v in e['random_success_seeds'])}) |")
    lines += ["", "| policies | Spearman rho | permutation p (two-sided) | verdict |", "| --- | --- | --- | --- |"]
    for key, label in (("all", "all arenas"), ("enclosed", "enclosed arenas (open left out)")):
        c = a[f"correlation_{key}"]
        lines.append(f"| {label}: {c['policies']} | {c['spearman_rho']:+.2f} | {c['p_value']:.4f} | "
                     f"{a[f'verdict_{key}']} |")
    lines += ["", "Adjacent arenas by training utilization (the claim predicts the first ahead):", "",
              "| higher utilization | lower utilization | success difference [95 % CI] | ordered as claimed |",
              "| --- | --- | --- | --- |"]
    for p in a["ordering"]:
        mark = "yes" if p["as_claimed"] else ("no: the reverse" if p["against_claim"] else "not resolved")
        lines.append(f"| {p['higher_utilization']} | {p['lower_utilization']} | "
                     f"{100 * p['success_difference']:+.1f} [{100 * p['ci95'][0]:+.1f}, {100 * p['ci95'][1]:+.1f}] | "
                     f"{mark} |")
    return "\n".join(lines)


def write_figure(doc: dict, out: Path) -> Path:
    from mjxnav.viz import plots

    return plots.save(claim_figure(doc), out / "claim.png")


def claim_figure(doc: dict):
    """Success on the random layouts against training utilization, one point per policy."""
    from mjxnav.viz import plots

    fig = plots.new_figure(5.0, 3.6)
    ax = fig.add_subplot()
    arenas = list(doc["analysis"]["arenas"])
    for k, arena in enumerate(arenas):
        mine = [r for r in doc["analysis"]["policies"] if r["arena"] == arena]
        ax.scatter([100 * r["train_utilization"] for r in mine], [100 * r["random_success"] for r in mine],
                   color=f"C{k}", label=arena)
    c = doc["analysis"]["correlation_all"]
    ax.set_xlabel("LiDAR utilization in training (%)")
    ax.set_ylabel("success on held-out random layouts (%)")
    ax.set_title(f"one point per policy; Spearman rho {c['spearman_rho']:+.2f}, p {c['p_value']:.3f}",
                 fontsize=9)
    ax.legend(fontsize=7)
    return fig


def run(ablation_dir: str | Path, out_dir: str | Path | None = None, figures: bool = True) -> dict:
    ablation_dir = Path(ablation_dir)
    ablation = common.load_json(ablation_dir / "results.json")
    out = Path(out_dir) if out_dir else ablation_dir / NAME
    doc = {"experiment": NAME, "ablation": str(ablation_dir), "budget": ablation["budget"]["name"],
           "seeds": ablation["seeds"], "random_trials": ablation.get("random_trials", ablation["trials"]),
           "alpha": ALPHA, "analysis": analyse(ablation)}
    markdown = tables(doc)
    common.write_outputs(out, doc, markdown)
    if figures:
        write_figure(doc, out)
    print(markdown)
    return doc


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog=f"python -m experiments.{NAME}", description=__doc__.split("\n\n")[0])
    p.add_argument("--ablation", default=str(common.RESULTS_DIR / "wall_size_ablation"),
                   help="a wall-size ablation's output folder (its results.json)")
    p.add_argument("--out", default=None, help="output folder (default ABLATION/utilization_claim)")
    p.add_argument("--no-figures", action="store_true")
    args = p.parse_args(argv)
    path = Path(args.ablation) / "results.json"
    if not path.is_file():
        print(f"error: --ablation: no results.json in {args.ablation}", file=sys.stderr)
        return 2
    try:
        run(args.ablation, args.out, not args.no_figures)
    except KeyError as e:
        print(f"error: --ablation: {path} lacks {e} (not a wall-size ablation's results?)", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
