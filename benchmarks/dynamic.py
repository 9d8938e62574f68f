"""The dynamic section: env steps/s of issue 39's `dynamic` level with 12 moving cylinders
beside the static `random` level, side by side at each num_envs of the sweep and backend.

Both run the same configuration but for the scenario: 12 cylinder slots
(`ArenaConfig.max_cylinders=12`) and `dynamic_num_cylinders=(12, 12)`, so the LiDAR casts
against as many slots in both and the ratio is the cost of the motion (`mjxnav.sim.motion`,
vectorized over cylinders, pairwise contacts O(12^2)) and of the dynamic draws at auto-reset.
`ratio_dynamic_over_random` is the issue's cost target (>= 0.85). `python -m benchmarks.bench
--sections dynamic --num-envs 4096,65536` on the GPU; `--quick` for a CPU smoke run.
"""

from __future__ import annotations

import dataclasses

import jax

from benchmarks.harness import (
    Clock,
    Settings,
    env_config,
    fmt_rate,
    guarded,
    log,
    make_env,
    measure_env_step,
    skipped,
)
from benchmarks.report import Report
from mjxnav.config import ArenaConfig, to_dict

DYNAMIC_ARENA = ArenaConfig(max_cylinders=12, dynamic_num_cylinders=(12, 12))
"""The arena of both sides: 12 cylinder slots; dynamic always draws 12 moving cylinders."""
LEVELS = ("random", "dynamic")


def level_config(backend: str, level: str):
    return dataclasses.replace(env_config(backend, DYNAMIC_ARENA), scenario=level)


def dynamic_section(settings: Settings, clock: Clock, report: Report, key: jax.Array) -> dict:
    """Per backend and num_envs: env steps/s of `random` and of `dynamic`, and their ratio."""
    backends = [b for b in ("rigid", "mjx") if b in settings.backends]
    out = {
        "what": "NavEnv.step as in the env section, arena 'random' (static) against 'dynamic' "
                "(12 moving cylinders), both with 12 cylinder slots",
        "config": {b: {lv: to_dict(level_config(b, lv)) for lv in LEVELS} for b in backends},
        "points": [],
    }
    report.data["sections"]["dynamic"] = out
    for n in sorted(settings.sweep_num_envs):
        for backend in backends:
            point = {"backend": backend, "num_envs": n}
            for level in LEVELS:
                label = f"dynamic-section {backend} {level} num_envs={n}"
                if clock.late():
                    point[level] = skipped("time budget")
                    continue
                point[level] = guarded(clock, label, measure_env_step,
                                       make_env(level_config(backend, level)), n, settings,
                                       jax.random.fold_in(key, n))
                if point[level]["status"] == "ok":
                    log(clock, f"{label}: {fmt_rate(point[level]['env_steps_per_s'])} steps/s")
            rates = [point[lv].get("env_steps_per_s") for lv in LEVELS]
            point["ratio_dynamic_over_random"] = (rates[1] / rates[0] if all(rates) else None)
            statuses = [point[lv]["status"] for lv in LEVELS]
            point["status"] = next((st for st in statuses if st != "ok"), "ok")
            out["points"].append(point)
            report.save(clock)
    return out


def markdown(section: dict, table) -> list[str]:
    """The section's lines of results.md (`table` is the report's markdown table maker)."""
    rows = [[p["backend"], str(p["num_envs"]), fmt_rate(p["random"].get("env_steps_per_s")),
             fmt_rate(p["dynamic"].get("env_steps_per_s")),
             "-" if p["ratio_dynamic_over_random"] is None else f"{p['ratio_dynamic_over_random']:.3f}",
             p["status"]] for p in section["points"]]
    return ["## Moving obstacles: dynamic (12 moving cylinders) against random, env steps/s", "",
            table(["backend", "num_envs", "random", "dynamic", "dynamic / random", "status"], rows),
            ""]
