"""What a sweep writes at the end: per-member results, per-setting means over seeds, curves."""

from __future__ import annotations

import datetime
from pathlib import Path

import jax
import numpy as np

from mjxnav.config import (
    TrainConfig,
    to_dict,
)
from mjxnav.evaluation.stats import seed_interval, wilson_interval
from mjxnav.learn import checkpoint as ckpt
from mjxnav.runs.sweep import SweepResult, grid_of, member_config, write_curves
from mjxnav.viz import plots

# ------------------------------------------------------------------------------ reporting


def aggregate(members, finals) -> dict:
    """Per setting: mean rate over its seeds, each seed's rate, the pooled 95 % Wilson interval
    (trials; every seed flies the same layouts, so it leaves seed-to-seed variance out) and the
    seed-level 95 % t interval over the seeds' rates (`<rate>_ci95_seeds`; NaN for one seed)."""

    groups: dict[str, list[int]] = {}
    for i, m in enumerate(members):
        groups.setdefault(m.setting_name, []).append(i)
    out = {}
    for name, idx in groups.items():
        n = finals[idx[0]]["trials"]
        entry = {"seeds": [members[i].seed for i in idx], "trials_per_seed": n}
        for rate in ("success", "collision", "timeout", "reached"):
            values = [finals[i][f"{rate}_rate"] for i in idx]
            k = int(round(sum(v * n for v in values)))
            entry[f"{rate}_rate"] = float(np.mean(values))
            entry[f"{rate}_rate_seeds"] = values
            entry[f"{rate}_ci95"] = list(wilson_interval(k, n * len(idx)))
            entry[f"{rate}_ci95_seeds"] = list(seed_interval(values)[1:])
        out[name] = entry
    return out


def markdown(result: SweepResult, groups: dict, config: TrainConfig) -> str:
    pct = lambda r: f"{100 * r:.0f} %"  # noqa: E731
    ci = lambda c: f"[{100 * c[0]:.0f}, {100 * c[1]:.0f}]"  # noqa: E731
    lines = [f"Held-out evaluation: {config.eval_trials} `{config.eval_scenario}` layouts per member "
             f"(seed {config.eval_seed}), policy mean, after "
             f"{result.timing['env_steps_per_member']:,} env steps per member.", "",
             "| setting | seeds | success (mean) | per seed | pooled 95 % CI (trials) "
             "| 95 % t over seeds | collision | timeout |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, g in groups.items():
        over_seeds = (ci(g["success_ci95_seeds"]) if len(g["seeds"]) > 1 else "(one seed)")
        lines.append(f"| {name} | {','.join(map(str, g['seeds']))} | {pct(g['success_rate'])} | "
                     f"{' / '.join(f'{100 * v:.0f}' for v in g['success_rate_seeds'])} | "
                     f"{ci(g['success_ci95'])} | {over_seeds} | {pct(g['collision_rate'])} | "
                     f"{pct(g['timeout_rate'])} |")
    lines += ["", "| member | success [95 % CI] | collision | timeout | reached |", "| --- | --- | --- | --- | --- |"]
    for m, s in zip(result.members, result.finals):
        lines.append(f"| {m.name} | {pct(s['success_rate'])} {ci(s['success_ci95'])} | "
                     f"{pct(s['collision_rate'])} | {pct(s['timeout_rate'])} | {pct(s['reached_rate'])} |")
    t = result.timing
    rate = t["steps_per_s_all_members"]
    speed = f" ({rate / 1e6:.2f} M env steps/s over all members)" if rate else ""
    segments = t["segments"]
    where = f" in the last of {segments} segments (a resumed sweep)" if segments > 1 else ""
    lines += ["", f"Compile {t['compile_s']:.1f} s, training {t['train_s']:.1f} s{speed}, "
              f"evaluations {t['eval_s']:.1f} s; the chunk compiled {t['compilations_of_chunk']} "
              f"time(s){where}."]
    if result.nan_members:
        lines.append(f"Non-finite loss or parameters (kept their last finite policy): "
                     f"{', '.join(result.nan_members)}.")
    return "\n".join(lines)


def curves_figure(result: SweepResult, path: Path) -> Path:

    fig = plots.new_figure(11.0, 4.2)
    ax_s, ax_c = fig.subplots(1, 2)
    names = sorted({m.setting_name for m in result.members})
    colors = {n: f"C{i % 10}" for i, n in enumerate(names)}
    ev = result.curves["eval"]
    steps = np.asarray(ev["env_steps"]) / 1e6
    for key, ax in (("success", ax_s), ("collision", ax_c)):
        values = np.asarray(ev[key]) * 100  # (E, M)
        seen = set()
        for i, m in enumerate(result.members):
            label = m.setting_name if m.setting_name not in seen else None
            seen.add(m.setting_name)
            ax.plot(steps, values[:, i], "-o", ms=3, color=colors[m.setting_name], alpha=0.8, label=label)
        ax.set_xlabel("env steps per member (M)")
        ax.set_ylabel(f"held-out {key} (%)")
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
    ax_s.legend(fontsize=7)
    fig.suptitle("sweep: one line per member, colored by setting", fontsize=9)
    return plots.save(fig, path)


def sweep_record(config: TrainConfig, members, argv) -> dict:
    """config.json's content: the base config, the members and their grid, versions, device,
    command line."""
    return {
        "config": to_dict(config),
        "members": [{"name": m.name, "seed": m.seed, "settings": dict(m.settings)} for m in members],
        "grid": grid_of(members),
        "versions": ckpt.versions(), "device": ckpt.device_info(), "argv": list(argv),
    }




def write_outputs(out: Path, config: TrainConfig, result: SweepResult, argv) -> list[Path]:
    groups = aggregate(result.members, result.finals)
    record = {**sweep_record(config, result.members, argv),
              "finished": datetime.datetime.now().isoformat(timespec="seconds")}
    ckpt.atomic_write_json(out / "config.json", record)
    write_curves(out, [m.name for m in result.members], result.curves)
    results = {"eval": {"scenario": config.eval_scenario, "trials": config.eval_trials,
                        "seed": config.eval_seed},
               "settings": groups,
               "members": {m.name: s for m, s in zip(result.members, result.finals)},
               "nan_members": result.nan_members, "timing": result.timing,
               "device": ckpt.device_info()}
    ckpt.atomic_write_json(out / "results.json", ckpt.jsonable(results))
    ckpt.atomic_write(out / "results.md", (markdown(result, groups, config) + "\n").encode())
    paths = [out / "config.json", out / "curves.json", out / "results.json", out / "results.md",
             curves_figure(result, out / "curves.png")]
    for i, m in enumerate(result.members):
        params = jax.tree.map(lambda x: np.asarray(x[i]), result.params)
        ckpt.save_policy(out / "members" / m.name, params, member_config(config, m),
                         {"seed": m.seed, "env_steps": result.timing["env_steps_per_member"],
                          "sweep_member": m.name})
    return paths
