"""The report of `experiments.wall_size_decisive`: per-seed tables, seed-level means with t
intervals beside pooled Wilson intervals, the transfer matrix, the differences between the 6x6
and 12x12 policies per test room (Welch and bootstrap over seeds), the training curves, and the
figures (drawn from results.json alone, so the notebook draws them from the committed file).

results.json: `policies` lists one entry per (arm, arena, mode) in `ARMS` order, each with
`seeds`, `scenarios[name]` (`experiments.common.aggregate` over the seeds plus
`success_seed_t95` = (mean, low, high), `mjxnav.evaluation.seed_interval`) and its sweep's
`training` (periodic held-out success per member over env steps, timing, device);
`differences` lists the seed-level differences (`kind` "size": 6x6 minus 12x12 policies of one
arm; "mechanism": D minus A in one arena; "budget": 40 M minus 10 M steps), each with the
Welch interval (`seed_difference_interval`) and the percentile bootstrap
(`seed_bootstrap_difference`).
"""

from __future__ import annotations

import datetime
import json
import platform
import sys
from pathlib import Path

import numpy as np

from experiments import common

SIZE_PAIR = ("6x6", "12x12")
MECHANISM = (("D", "A"),)
BUDGET = (("A", "C-A"), ("B", "C-B"))


def sweep_summary(folder: Path) -> dict:
    """A finished sweep's training record: its periodic held-out evaluation and training
    success per member over env steps (curves.json), steps per member, timing and device."""
    curves = json.loads((folder / "curves.json").read_text())
    results = json.loads((folder / "results.json").read_text())
    config = json.loads((folder / "config.json").read_text())
    ev = curves.get("eval") or {}
    return {"folder": str(folder), "members": curves["members"],
            "env_steps": curves["env_steps"], "train_success": curves["train"]["episode/success"],
            "eval_env_steps": ev.get("env_steps", []), "eval_success": ev.get("success", []),
            "eval_trials": results["eval"]["trials"], "eval_scenario": results["eval"]["scenario"],
            "env_steps_per_member": results["timing"]["env_steps_per_member"],
            "timing": results["timing"], "device": config.get("device"), "command": config.get("argv"),
            "nan_members": results.get("nan_members", []),
            "config": {k: config["config"][k] for k in ("env", "ppo")}}


def seed_level(per_seed: list[dict]) -> dict:
    """`common.aggregate` of per-seed summaries plus `success_seed_t95` (mean, low, high)."""
    from mjxnav.evaluation import seed_interval

    out = common.aggregate(per_seed)
    values = out["success_rate_seeds"]
    out["success_seed_t95"] = list(seed_interval(values)) if len(values) > 1 else [values[0], None, None]
    return out


def difference(a: list[float], b: list[float]) -> dict:
    """mean(a) - mean(b) over seeds with Welch's and the bootstrap's 95 % intervals."""
    from mjxnav.evaluation import seed_bootstrap_difference, seed_difference_interval

    return {"a_seeds": list(a), "b_seeds": list(b),
            "welch": list(seed_difference_interval(a, b)),
            "bootstrap": list(seed_bootstrap_difference(a, b))}


def build(evals: dict, sweeps: dict, trials: int, seed: int, arms: dict, scenarios, rooms) -> dict:
    """results.json's document from {(arm, arena): decisive_eval.json's doc} and
    {(arm, arena): sweep_summary}; `arms` {arm: arenas} gives the order, `scenarios` the
    evaluation scenarios, `rooms` those of the test-room-size figure."""
    from mjxnav.learn.checkpoint import device_info, versions

    policies = []
    for arm, arenas in arms.items():
        for arena in arenas:
            if (arm, arena) not in evals:
                continue
            e = evals[(arm, arena)]
            for mode, per_seed in e["modes"].items():
                policies.append({"arm": arm, "arena": arena, "mode": mode, "seeds": e["seeds"],
                                 "scenarios": {s: seed_level([d[s] for d in per_seed]) for s in scenarios},
                                 "training": sweeps[(arm, arena)]})
    return {"experiment": "wall_size_decisive", "trials": trials, "eval_seed": seed,
            "scenarios": list(scenarios), "room_scenarios": list(rooms),
            "arms": {a: list(v) for a, v in arms.items()},
            "policies": policies, "differences": differences(policies),
            "machine": {**device_info(), "python": platform.python_version()},
            "versions": versions(), "argv": list(sys.argv),
            "written": datetime.datetime.now().isoformat(timespec="seconds")}


def differences(policies: list[dict]) -> list[dict]:
    """The seed-level differences of the module docstring, per scenario, where both sides
    have at least 2 seeds."""
    by = {(p["arm"], p["arena"], p["mode"]): p for p in policies}
    pairs = []
    for (arm, arena, mode) in by:
        if arena == SIZE_PAIR[0] and (arm, SIZE_PAIR[1], mode) in by:
            pairs.append(("size", by[(arm, arena, mode)], by[(arm, SIZE_PAIR[1], mode)]))
        for kind, table in (("mechanism", MECHANISM), ("budget", BUDGET)):
            for a, b in table:
                if arm == a and (b, arena, mode) in by:
                    pairs.append((kind, by[(arm, arena, mode)], by[(b, arena, mode)]))
    out = []
    for kind, p, q in pairs:
        if len(p["seeds"]) < 2 or len(q["seeds"]) < 2:
            continue
        for name, s in p["scenarios"].items():
            d = difference(s["success_rate_seeds"], q["scenarios"][name]["success_rate_seeds"])
            out.append({"kind": kind, "scenario": name, "mode": p["mode"],
                        "a": f"{p['arm']} {p['arena']}", "b": f"{q['arm']} {q['arena']}", **d})
    return out


def label(p: dict) -> str:
    """"A 6x6" or "B 6x6 (sampled)"."""
    return f"{p['arm']} {p['arena']}" + (" (sampled)" if p["mode"] != "mean" else "")


def pp(x) -> str:
    """A difference of rates in percentage points, signed."""
    return f"{100 * x:+.1f}"


def _interval(lo_hi) -> str:
    lo, hi = lo_hi
    return "-" if lo is None or hi is None or not np.isfinite(lo) else f"[{100 * lo:.1f}, {100 * hi:.1f}]"


def tables(doc: dict) -> str:
    """results.md."""
    scen = doc["scenarios"]
    pols = doc["policies"]
    steps = sorted({p["training"]["env_steps_per_member"] for p in pols})
    lines = ["# The wall-size result, settled (issue 41)", "",
             f"{len(pols)} policy groups (arm, training arena, action mode), seeds "
             f"{', '.join(map(str, sorted({s for p in pols for s in p['seeds']})))}; {doc['trials']} held-out "
             f"trials per member and scenario (evaluation seed {doc['eval_seed']}). Steps per member: "
             f"{', '.join(f'{s:,}' for s in steps)}. Arms: `experiments/wall_size_decisive.py`.", ""]
    if max(steps) < 1_000_000:
        lines += ["**Toy budget: these policies are untrained; the numbers test the pipeline, "
                  "they are not results.**", ""]
    lines += ["## Success, seed level: mean over seeds [95 % t interval over seeds]", "",
              "| policies | " + " | ".join(scen) + " |", "| --- |" + " --- |" * len(scen)]
    for p in pols:
        cells = [f"{100 * p['scenarios'][s]['success_rate']:.1f} "
                 f"{_interval(p['scenarios'][s]['success_seed_t95'][1:])}" for s in scen]
        lines.append(f"| {label(p)} | " + " | ".join(cells) + " |")
    lines += ["", "## Success, pooled trials: mean [95 % Wilson interval of the seeds x trials]", "",
              "(binomial noise only: narrower than a retrained seed would show)", "",
              "| policies | " + " | ".join(scen) + " |", "| --- |" + " --- |" * len(scen)]
    for p in pols:
        cells = [f"{100 * p['scenarios'][s]['success_rate']:.1f} {_interval(p['scenarios'][s]['success_ci95'])}"
                 for s in scen]
        lines.append(f"| {label(p)} | " + " | ".join(cells) + " |")
    lines += ["", "## Collision rate (mean over seeds)", "",
              "| policies | " + " | ".join(scen) + " |", "| --- |" + " --- |" * len(scen)]
    for p in pols:
        lines.append(f"| {label(p)} | " + " | ".join(f"{100 * p['scenarios'][s]['collision_rate']:.1f}"
                                                     for s in scen) + " |")
    for kind, title in (("size", "6x6 minus 12x12 policies, per test room (the wall-size effect)"),
                        ("mechanism", "D (LiDAR range changed) minus A, same arena"),
                        ("budget", "40 M minus 10 M steps per member, same arm and arena")):
        rows = [d for d in doc["differences"] if d["kind"] == kind]
        if not rows:
            continue
        lines += ["", f"## {title}", "", "Percentage points; Welch's t interval and the percentile "
                  "bootstrap over seeds (10,000 resamples; narrower with few seeds).", "",
                  "| a - b | mode | scenario | difference | Welch 95 % | bootstrap 95 % |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for d in rows:
            lines.append(f"| {d['a']} - {d['b']} | {d['mode']} | {d['scenario']} | {pp(d['welch'][0])} | "
                         f"{_interval(d['welch'][1:])} | {_interval(d['bootstrap'][1:])} |")
    lines += ["", "## Per seed: success (%)", ""]
    for p in pols:
        lines += [f"### {label(p)}", "", "| seed | " + " | ".join(scen) + " |", "| --- |" + " --- |" * len(scen)]
        for i, seed in enumerate(p["seeds"]):
            lines.append(f"| {seed} | " + " | ".join(f"{100 * p['scenarios'][s]['success_rate_seeds'][i]:.1f}"
                                                      for s in scen) + " |")
        lines.append("")
    lines += ["## Training", "", "| arm | arena | steps per member | last periodic success on "
              "`random` (%, per member) | train s (compile) | steps/s | device |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
    for p in pols:
        if p["mode"] != "mean":
            continue
        t = p["training"]
        last = t["eval_success"][-1] if t["eval_success"] else []
        dev = (t.get("device") or {}).get("device_kind", "?")
        sps = t["timing"].get("steps_per_s_all_members")
        lines.append(f"| {p['arm']} | {p['arena']} | {t['env_steps_per_member']:,} | "
                     f"{', '.join(f'{100 * v:.0f}' for v in last)} | {t['timing']['train_s']:.0f} "
                     f"({t['timing']['compile_s']:.0f}) | {f'{sps:,.0f}' if sps else '-'} | {dev} |")
    m = doc["machine"]
    lines += ["", f"Evaluated on {m.get('backend')} ({m.get('device_kind')}), jax {doc['versions'].get('jax')}, "
              f"in {doc.get('wall_s', 0) / 60:.1f} min."]
    return "\n".join(lines)


def curves(doc: dict) -> dict:
    """curves.json: per "arm arena", the periodic held-out success (mean over members and per
    member) and the training success over env steps per member."""
    out = {}
    for p in doc["policies"]:
        if p["mode"] != "mean":
            continue
        t = p["training"]
        ev = np.asarray(t["eval_success"], float)
        out[f"{p['arm']} {p['arena']}"] = {
            "eval_env_steps": t["eval_env_steps"], "eval_success_members": t["eval_success"],
            "eval_success_mean": ev.mean(axis=1).tolist() if ev.size else [],
            "env_steps": t["env_steps"], "train_success_members": t["train_success"],
            "eval_scenario": t["eval_scenario"], "eval_trials": t["eval_trials"]}
    return out


# -------------------------------------------------------------------------------- figures


def transfer_figure(doc: dict):
    """Success (mean over seeds): rows the policy groups, columns the evaluation scenarios."""
    from mjxnav.viz import plots

    grid = [[p["scenarios"][s]["success_rate"] for s in doc["scenarios"]] for p in doc["policies"]]
    return plots.heatmap_figure([label(p) for p in doc["policies"]], doc["scenarios"], grid,
                                title="success, mean over seeds", ylabel="policies")


def curves_figure(doc: dict):
    """Periodic held-out success over env steps, one panel per arm, one line per arena (mean
    over members, the members' range shaded)."""
    from mjxnav.viz import plots

    arms = list(dict.fromkeys(p["arm"] for p in doc["policies"]))
    fig = plots.new_figure(3.0 * len(arms), 3.0)
    axes = fig.subplots(1, len(arms), squeeze=False)[0]
    for ax, arm in zip(axes, arms):
        for k, p in enumerate(q for q in doc["policies"] if q["arm"] == arm and q["mode"] == "mean"):
            t = p["training"]
            if not t["eval_success"]:
                continue
            x = np.asarray(t["eval_env_steps"]) / 1e6
            v = 100 * np.asarray(t["eval_success"], float)
            ax.plot(x, v.mean(axis=1), "o-", ms=3, color=f"C{k}", label=p["arena"])
            ax.fill_between(x, v.min(axis=1), v.max(axis=1), color=f"C{k}", alpha=0.2)
        ax.set_title(f"arm {arm}", fontsize=9)
        ax.set_xlabel("env steps per member (M)")
        ax.set_ylim(0, 100)
        ax.legend(fontsize=7)
    axes[0].set_ylabel("held-out success on random (%)")
    return fig


def room_size_figure(doc: dict):
    """Success against the test room's size band, one panel per arm and mode, one line per
    training arena (mean over seeds, 95 % t interval)."""
    from mjxnav.viz import plots

    rooms = doc["room_scenarios"]
    groups = list(dict.fromkeys((p["arm"], p["mode"]) for p in doc["policies"]))
    fig = plots.new_figure(3.0 * len(groups), 3.0)
    axes = fig.subplots(1, len(groups), squeeze=False)[0]
    x = np.arange(len(rooms))
    for ax, (arm, mode) in zip(axes, groups):
        for k, p in enumerate(q for q in doc["policies"] if (q["arm"], q["mode"]) == (arm, mode)):
            t95 = np.array([p["scenarios"][s]["success_seed_t95"] for s in rooms], float)
            mean = 100 * t95[:, 0]
            lo = np.where(np.isfinite(t95[:, 1]), 100 * t95[:, 1], mean)
            hi = np.where(np.isfinite(t95[:, 2]), 100 * t95[:, 2], mean)
            ax.errorbar(x + 0.05 * k, mean, yerr=[mean - lo, hi - mean], fmt="o-", capsize=3,
                        color=f"C{k}", label=f"trained {p['arena']}")
        ax.set_xticks(x, rooms, fontsize=7)
        ax.set_title(f"arm {arm}" + (f" ({mode})" if mode != "mean" else ""), fontsize=9)
        ax.set_ylim(-5, 105)
        ax.legend(fontsize=7)
    axes[0].set_ylabel("success (%), mean over seeds")
    return fig


def write(doc: dict, out: Path, figures: bool = True) -> list[Path]:
    """results.json, results.md, curves.json and (with `figures`) transfer.png, curves.png,
    room_size.png in `out`."""
    from mjxnav.learn.checkpoint import atomic_write_json, jsonable
    from mjxnav.viz import plots

    paths = common.write_outputs(out, doc, tables(doc))
    atomic_write_json(out / "curves.json", jsonable(curves(doc)))
    paths.append(out / "curves.json")
    if figures:
        for name, fn in (("transfer", transfer_figure), ("curves", curves_figure),
                         ("room_size", room_size_figure)):
            paths.append(plots.save(fn(doc), out / f"{name}.png"))
    return paths
