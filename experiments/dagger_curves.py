"""Curves of DAgger runs (`python -m mjxnav.distill`) side by side: one line per run.

    python -m experiments.dagger_curves --out DIR seed0=runs/dagger_s0 seed1=runs/dagger_s1

Each argument is LABEL=RUN_DIR, a run directory of `mjxnav.distill` (its metrics.jsonl). Plots,
against the DAgger iteration, the student's success and collision rates on the training
episodes it flew itself (beta < 1 leaves it a share of them) and on the held-out evaluations,
and the BC loss. Writes curves.png and curves.json (the numbers plotted) under DIR.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from mjxnav.io_safe import BadJSON, atomic_write, load_json

SERIES = ("student/success", "student/collision", "eval/success_rate", "eval/collision_rate",
          "bc/loss")


def read_run(run_dir: Path) -> dict[str, list]:
    """Per series, [(iteration, value), ...] from run_dir/metrics.jsonl (None values skipped)."""
    path = run_dir / "metrics.jsonl"
    if not path.is_file():
        raise FileNotFoundError(f"{run_dir}: no metrics.jsonl (not a run of mjxnav.distill)")
    out: dict[str, list] = {k: [] for k in SERIES}
    for line in path.read_text().splitlines():
        record = json.loads(line)
        for key in SERIES:
            if record.get(key) is not None:
                out[key].append((record["iteration"], float(record[key])))
    return out


def plot(curves: dict[str, dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    panels = (("success", ("student/success", "eval/success_rate")),
              ("collision", ("student/collision", "eval/collision_rate")),
              ("BC loss (MSE)", ("bc/loss",)))
    for ax, (title, keys) in zip(axes, panels):
        for label, series in curves.items():
            for key in keys:
                if series[key]:
                    x, y = zip(*series[key])
                    style = "o-" if key.startswith("eval/") else "-"
                    where = "held-out" if key.startswith("eval/") else "own episodes"
                    ax.plot(x, y, style, label=f"{label}, {where}" if len(keys) > 1 else label)
        ax.set_title(title)
        ax.set_xlabel("DAgger iteration")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    axes[2].set_yscale("log")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("runs", nargs="+", help="LABEL=RUN_DIR")
    args = parser.parse_args(argv)
    curves = {}
    try:
        for spec in args.runs:
            label, sep, folder = spec.partition("=")
            if not sep or not label or not folder:
                raise ValueError(f"runs: each argument is LABEL=RUN_DIR (got {spec!r})")
            load_json(Path(folder) / "config.json")  # a readable run directory
            curves[label] = read_run(Path(folder))
    except (ValueError, FileNotFoundError, BadJSON) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / "curves.json", json.dumps(curves, indent=1).encode())
    plot(curves, out / "curves.png")
    print(f"wrote {out / 'curves.png'} and {out / 'curves.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
