"""The mjx_variants section: the MJX physics paths of issue 40 side by side, stage by stage.

For each variant of `VARIANTS` (an `EnvConfig.substep_unroll` and an `EnvConfig.mjx_trim`), at
`Settings.stage_num_envs`: 20 x `Quadrotor.physics_step` under fixed rotor commands (the
physics alone), `Quadrotor.control_period` on each env's `NavEnv.physics_model` (the cascade
and the physics, as the step calls it) and the full `NavEnv.step`, with the harness of every
other section, in one process so that the ratios compare like with like. `unroll4` is today's
default program (the `stages` section's `mjx_physics`, `control_period_mjx` and
`env_step_mjx`).
"""

from __future__ import annotations

import dataclasses

import jax

from benchmarks.harness import (Clock, Settings, env_config, fmt_rate, guarded, log, make_env,
                                measure, measure_env_step, reset_batch, skipped)
from benchmarks.report import Report, _md_table
from mjxnav.config import to_dict

VARIANTS = {
    "unroll1": (1, False, "jax"), "unroll2": (2, False, "jax"), "unroll4": (4, False, "jax"),
    "unroll20": (20, False, "jax"), "trim_unroll1": (1, True, "jax"),
    "trim_unroll4": (4, True, "jax"), "trim_unroll20": (20, True, "jax"),
    "warp_unroll1": (1, True, "warp"), "warp_unroll4": (4, True, "warp"),
}
"""name -> (substep_unroll, mjx_trim, mjx_impl); "unroll4" is the default EnvConfig. The warp
rows fail with "warp-lang is not installed" without the `cuda` extra."""

STAGES = ("physics", "control_period", "env_step")


def variant_config(name: str):
    unroll, trim, impl = VARIANTS[name]
    return dataclasses.replace(env_config("mjx"), substep_unroll=unroll, mjx_trim=trim,
                               mjx_impl=impl)


def _physics(env, state, num_envs: int, settings: Settings, key: jax.Array) -> dict:
    """env.vehicle.substeps physics steps, each a control period's worth unrolled as the
    variant's control period does, under fixed per-env rotor commands (hover +- 2 %)."""
    vehicle = env.vehicle
    cmd = vehicle.params.hover_thrust_n() * (1.0 + 0.02 * jax.random.normal(key, (num_envs, 4)))

    def one(phys, rotor_cmd, layout):
        model = env.physics_model(layout)
        return jax.lax.scan(lambda p, _: (vehicle.physics_step(p, rotor_cmd, model), None), phys,
                            None, length=vehicle.substeps, unroll=vehicle.unroll)[0]

    def body(carry, _):
        phys, rotor_cmd, layout = carry
        return jax.vmap(one)(phys, rotor_cmd, layout), rotor_cmd, layout

    return measure(body, (state.pipeline_state, cmd, state.info["nav"].layout), None, num_envs,
                   settings)


def _control_period(env, state, num_envs: int, settings: Settings, key: jax.Array) -> dict:
    commands = env.config.max_speed_cmd_mps * jax.random.uniform(
        key, (settings.scan_steps, num_envs, 2), minval=-1.0, maxval=1.0)

    def one(phys, ctrl, command, layout):
        return env.vehicle.control_period(phys, ctrl, command, env.physics_model(layout))

    def body(carry, command):
        phys, ctrl, layout = carry
        phys, ctrl = jax.vmap(one)(phys, ctrl, command, layout)
        return phys, ctrl, layout

    nav = state.info["nav"]
    return measure(body, (state.pipeline_state, nav.ctrl, nav.layout), commands, num_envs, settings)


def mjx_variants_section(settings: Settings, clock: Clock, report: Report, key: jax.Array) -> dict:
    """Every stage of STAGES for every variant of VARIANTS at settings.stage_num_envs."""
    n = settings.stage_num_envs
    out = {"what": "MJX variants (EnvConfig.substep_unroll, EnvConfig.mjx_trim) stage by stage, "
                   "jax.vmap over num_envs, lax.scan of scan_steps calls",
           "num_envs": n, "variants": {}, "config": to_dict(env_config("mjx"))}
    report.data["sections"]["mjx_variants"] = out
    for i, name in enumerate(settings.mjx_variants or tuple(VARIANTS)):
        unroll, trim, impl = VARIANTS[name]
        row = {"substep_unroll": unroll, "mjx_trim": trim, "mjx_impl": impl}
        out["variants"][name] = row
        try:
            env = make_env(variant_config(name))
        except Exception as e:  # noqa: BLE001 - e.g. warp-lang missing: the other rows go on
            error = {"status": "error", "error": f"{type(e).__name__}: {str(e)[:500]}"}
            row.update({stage: error for stage in STAGES})
            log(clock, f"mjx_variants {name}: {error['error']}")
            continue
        k_reset, k_stage = jax.random.split(jax.random.fold_in(key, i))
        state = None
        for stage in STAGES:
            label = f"mjx_variants {name} {stage}"
            if clock.late():
                row[stage] = skipped("time budget")
                continue
            if stage == "env_step":
                record = guarded(clock, label, measure_env_step, env, n, settings, k_reset)
            else:
                if state is None:
                    state = reset_batch(env, n, k_reset)[0]
                fn = _physics if stage == "physics" else _control_period
                record = guarded(clock, label, fn, env, state, n, settings, k_stage)
            row[stage] = record
            if record["status"] == "ok":
                log(clock, f"{label}: {fmt_rate(record['env_steps_per_s'])} env steps/s, "
                           f"{record['ms_per_step']:.3f} ms, compile {record['compile_s']:.1f} s")
            out["markdown"] = markdown(out)
            report.save(clock)
    base = out["variants"].get("unroll4", {})
    for row in out["variants"].values():
        for stage in STAGES:
            mine, ref = row.get(stage, {}), base.get(stage, {})
            if mine.get("env_steps_per_s") and ref.get("env_steps_per_s"):
                mine["speedup_over_unroll4"] = mine["env_steps_per_s"] / ref["env_steps_per_s"]
    out["markdown"] = markdown(out)
    return out


def markdown(out: dict) -> str:
    """The section's table: env steps/s (and x today's default) per variant and stage."""
    def cell(r: dict) -> str:
        if r.get("status") != "ok":
            return r.get("status", "-")
        ratio = r.get("speedup_over_unroll4")
        return fmt_rate(r["env_steps_per_s"]) + ("" if ratio is None else f" ({ratio:.2f}x)")

    rows = [[name, str(row["substep_unroll"]), "yes" if row["mjx_trim"] else "no", row["mjx_impl"],
             *(cell(row.get(s, {})) for s in STAGES),
             *(f"{row.get(s, {}).get('compile_s', 0):.1f}" if row.get(s, {}).get("status") == "ok"
               else "-" for s in STAGES)]
            for name, row in out["variants"].items()]
    return "\n".join([
        f"## MJX variants at num_envs = {out['num_envs']} (env steps/s; x the default, unroll4)", "",
        ("physics: 20 x physics_step under fixed rotor commands; control_period: the cascade "
         "and the physics on each env's model; env_step: the full NavEnv.step."), "",
        _md_table(["variant", "substep_unroll", "mjx_trim", "mjx_impl", "physics", "control_period",
                   "env_step", "compile s physics", "compile s control", "compile s step"], rows)])
