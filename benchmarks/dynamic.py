"""The dynamic section: env steps/s of issue 39's `dynamic` level with 12 moving cylinders
beside the static `random` level and the `gpu` preset's mix (`random:1,random-dense:1`), each
under both auto-reset layout draws (`EnvConfig.layout_draw`, `mjxnav.task.autoreset`), side by
side at each num_envs of the sweep and backend.

Every point runs the same configuration but for the scenario and the draw: 12 cylinder slots
(`ArenaConfig.max_cylinders=12`) and `dynamic_num_cylinders=(12, 12)`, so the LiDAR casts
against as many slots in all and the dynamic / random ratio is the cost of the motion
(`mjxnav.sim.motion`, vectorized over cylinders, pairwise contacts O(12^2)) and of the draws at
auto-reset. "step" draws a layout for every env at every step; "rollout" draws one spare per env
at `NavEnv.refresh`, which the timed loop calls every `UNROLL_LENGTH` steps (the learner's
rollout: one jitted call of that many steps, whatever `--scan-steps`; a `lax.cond` on the step
count, so the other steps run no draw), its cost included.
`ratio_dynamic_over_random` per draw is the issue's cost target (>= 0.85).
`python -m benchmarks.bench --sections dynamic --num-envs 4096,65536` on the GPU;
`--num-envs 1024` (or `--quick`) on a CPU.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from benchmarks.harness import (
    Clock,
    Settings,
    env_config,
    fmt_rate,
    guarded,
    log,
    make_env,
    measure,
    memory_stats,
    random_actions,
    reset_batch,
    skipped,
    strong,
)
from benchmarks.report import Report
from mjxnav.config import ArenaConfig, PPOConfig, preset, to_dict
from mjxnav.task.env import NavEnv

DYNAMIC_ARENA = ArenaConfig(max_cylinders=12, dynamic_num_cylinders=(12, 12))
"""The arena of every level: 12 cylinder slots; dynamic always draws 12 moving cylinders."""
LEVELS = {"random": "random", "mix": preset("gpu").env.scenario, "dynamic": "dynamic"}
"""Column -> scenario: the static level, the gpu preset's training mix, the moving level."""
DRAWS = ("step", "rollout")
UNROLL_LENGTH = PPOConfig().unroll_length
"""Steps between refreshes in the timed loop: the learner's rollout (the gpu preset's, 32)."""


def level_config(backend: str, level: str, draw: str = "step"):
    return dataclasses.replace(env_config(backend, DYNAMIC_ARENA), scenario=LEVELS[level],
                               layout_draw=draw)


def measure_rollouts(env: NavEnv, num_envs: int, settings: Settings, key: jax.Array) -> dict:
    """`NavEnv.step`, vmapped, under random actions after a random reset, with `NavEnv.refresh`
    (vmapped, fresh keys) before every UNROLL_LENGTH-th step, as the learner calls it (under
    "step" refresh is the identity)."""
    base = memory_stats()
    k_reset, k_act, k_refresh = jax.random.split(key, 3)
    state, reset_s = reset_batch(env, num_envs, k_reset)
    # One jitted call is one rollout (UNROLL_LENGTH steps, not --scan-steps): each holds one refresh.
    actions = random_actions(k_act, UNROLL_LENGTH, num_envs)
    step, refresh = jax.vmap(env.step), jax.vmap(env.refresh)

    def body(carry, action):
        state, count = carry

        def fresh(s):
            return strong(refresh(s, jax.random.split(jax.random.fold_in(k_refresh, count),
                                                      num_envs)))

        state = jax.lax.cond(count % UNROLL_LENGTH == 0, fresh, lambda s: s, state)
        return strong(step(state, action)), count + 1

    record = measure(body, (state, jnp.zeros((), jnp.int32)), actions, num_envs, settings,
                     steps=UNROLL_LENGTH, memory_base=base, copy_carry=False)
    record["reset_s"] = reset_s
    return record


def dynamic_section(settings: Settings, clock: Clock, report: Report, key: jax.Array) -> dict:
    """Per backend, num_envs and draw: env steps/s of each level, and dynamic / random."""
    backends = [b for b in ("rigid", "mjx") if b in settings.backends]
    out = {
        "what": "NavEnv.step as in the env section plus NavEnv.refresh every "
                f"{UNROLL_LENGTH} steps, arenas 'random' (static), the gpu preset's mix "
                f"'{LEVELS['mix']}' and 'dynamic' (12 moving cylinders), all with 12 cylinder "
                "slots, under layout_draw 'step' and 'rollout'",
        "unroll_length": UNROLL_LENGTH,
        "config": {b: {f"{lv}/{d}": to_dict(level_config(b, lv, d)) for lv in LEVELS
                       for d in DRAWS} for b in backends},
        "points": [],
    }
    report.data["sections"]["dynamic"] = out
    for n in sorted(settings.sweep_num_envs):
        for backend in backends:
            for draw in DRAWS:
                point = {"backend": backend, "num_envs": n, "layout_draw": draw}
                for level in LEVELS:
                    label = f"dynamic-section {backend} {draw} {level} num_envs={n}"
                    if clock.late():
                        point[level] = skipped("time budget")
                        continue
                    point[level] = guarded(clock, label, measure_rollouts,
                                           make_env(level_config(backend, level, draw)), n,
                                           settings, jax.random.fold_in(key, n))
                    if point[level]["status"] == "ok":
                        log(clock, f"{label}: {fmt_rate(point[level]['env_steps_per_s'])} steps/s")
                rates = [point[lv].get("env_steps_per_s") for lv in ("random", "dynamic")]
                point["ratio_dynamic_over_random"] = rates[1] / rates[0] if all(rates) else None
                statuses = [point[lv]["status"] for lv in LEVELS]
                point["status"] = next((st for st in statuses if st != "ok"), "ok")
                out["points"].append(point)
                report.save(clock)
    return out


def markdown(section: dict, table) -> list[str]:
    """The section's lines of results.md (`table` is the report's markdown table maker)."""
    rows = [[p["backend"], str(p["num_envs"]), p.get("layout_draw", "step"),
             *(fmt_rate(p[lv].get("env_steps_per_s")) if lv in p else "-" for lv in LEVELS),
             "-" if p["ratio_dynamic_over_random"] is None else f"{p['ratio_dynamic_over_random']:.3f}",
             p["status"]] for p in section["points"]]
    every = section.get("unroll_length", UNROLL_LENGTH)
    return [f"## Moving obstacles and the auto-reset draw: env steps/s (refresh every {every} steps)",
            "",
            table(["backend", "num_envs", "layout_draw", "random", "mix", "dynamic",
                   "dynamic / random", "status"], rows), ""]
