"""The result document of a run: `Report` (JSON and a markdown table beside it, rewritten
atomically after every measured point) and `render_markdown`, its tables."""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import re
import socket
from pathlib import Path
from typing import Any

import jax

from benchmarks.harness import Clock, Settings, fmt_rate
from mjxnav.learn import checkpoint
from mjxnav.config import EnvConfig, to_dict

SCHEMA = 1
"""Version of the result JSON layout."""

COMMAND = ["python", "-m", "benchmarks.bench"]
"""How a run is started (from the repository root); the result's `command` begins with it."""


def device_slug(device_kind: str, backend: str) -> str:
    """A short name of the accelerator for file names: "h100", "h200", "a100", "cpu", ..."""
    if backend == "cpu":
        return "cpu"
    kind = device_kind.lower()
    match = re.search(r"\b([a-z]{1,2}\d{2,4}[a-z]?)\b", kind.replace("nvidia", ""))
    if match:
        return match.group(1)
    return re.sub(r"[^a-z0-9]+", "-", kind).strip("-") or backend


class Report:
    """The result document; `save` rewrites its JSON and markdown atomically."""

    def __init__(self, out_dir: str | Path, tag: str, settings: Settings, argv: list[str]):
        machine = checkpoint.device_info()
        today = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d")
        stem = f"{today}_{device_slug(machine['device_kind'], machine['backend'])}_{tag}"
        out_dir = Path(out_dir)
        if (out_dir / f"{stem}.json").exists():
            stem += datetime.datetime.now(datetime.UTC).strftime("-%H%M%S")
        self.json_path = out_dir / f"{stem}.json"
        self.md_path = out_dir / f"{stem}.md"
        self.data: dict[str, Any] = {
            "schema": SCHEMA,
            "status": "running",
            "tag": tag,
            "date_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "command": [*COMMAND, *argv],
            "machine": {**machine, "hostname": socket.gethostname()},
            "devices": [str(d) for d in jax.devices()],
            "versions": checkpoint.versions(),
            "environment": {k: os.environ.get(k) for k in (
                "XLA_FLAGS", "XLA_PYTHON_CLIENT_PREALLOCATE", "XLA_PYTHON_CLIENT_MEM_FRACTION",
                "JAX_ENABLE_X64", "CUDA_VISIBLE_DEVICES")},
            "settings": dataclasses.asdict(settings),
            "sections": {},
            "errors": {},
            "elapsed_s": 0.0,
        }

    def save(self, clock: Clock | None = None) -> None:
        if clock is not None:
            self.data["elapsed_s"] = clock.elapsed()
        text = json.dumps(checkpoint.jsonable(self.data), indent=2, sort_keys=True) + "\n"
        checkpoint.atomic_write(self.json_path, text.encode())
        # Rendered from the JSON as written, so that the two files always agree.
        checkpoint.atomic_write(self.md_path, render_markdown(json.loads(text)).encode())


def env_point(report: Report, backend: str, num_envs: int, config: EnvConfig) -> dict | None:
    """The env section's ok record of this backend, num_envs and configuration, if measured."""
    env = report.data["sections"].get("env", {})
    if env.get("config", {}).get(backend) != to_dict(config):
        return None
    for point in env.get("points", []):
        if (point["backend"], point["num_envs"], point["status"]) == (backend, num_envs, "ok"):
            return {k: v for k, v in point.items() if k != "backend"}
    return None


def points_with_status(data: dict, status: str) -> list[str]:
    """Paths (section/.../index) of the records in data["sections"] with this status."""
    found = []

    def walk(node, path):
        if isinstance(node, dict):
            if node.get("status") == status:
                found.append(path)
            for k, val in node.items():
                walk(val, f"{path}/{k}")
        elif isinstance(node, list):
            for i, val in enumerate(node):
                walk(val, f"{path}[{i}]")

    walk(data["sections"], "")
    return found


# -------------------------------------------------------------------------------- markdown


STAGE_ORDER = ["env_step_mjx", "env_step_rigid", "mjx_physics", "mjx_physics_per_env_model",
               "rigid_physics", "controller", "control_period_mjx", "control_period_rigid",
               "lidar_scan", "layout_sampling", "env_reset", "reward_and_collision",
               "env_step_static_vehicle"]
"""Row order of the stages table (the JSON keeps them in a dict, sorted by name)."""


def _md_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _ms(x) -> str:
    return "-" if x is None else f"{x:.3f}"


def _s(x) -> str:
    return "-" if x is None else f"{x:.1f}"


def _kib(x) -> str:
    return "-" if x is None else f"{x / 1024:.1f}"


def _status(r: dict) -> str:
    return r.get("status", "-") if r.get("status") != "ok" else "ok"


def render_markdown(data: dict) -> str:
    """Markdown tables of a result document (as `Report.data` or the JSON file)."""
    m, v = data["machine"], data["versions"]
    parts = [
        f"# mjxnav benchmark: {data['tag']} ({data['status']})",
        "",
        (f"{data['date_utc']}, {m['device_count']} x {m['device_kind']} ({m['backend']}), host "
         f"{data['machine'].get('hostname', m.get('host'))} ({m['cpu_count']} CPUs); jax "
         f"{v.get('jax')}, jaxlib {v.get('jaxlib')}, mujoco {v.get('mujoco')}, mjx "
         f"{v.get('mujoco-mjx')}, brax {v.get('brax')}, flax {v.get('flax')}, optax "
         f"{v.get('optax')}; {data['elapsed_s']:.0f} s. `{' '.join(data['command'])}`"),
        "",
    ]
    sec = data["sections"]
    settings = data["settings"]
    if "env" in sec:
        rows = [[p["backend"], str(p["num_envs"]), fmt_rate(p.get("env_steps_per_s")),
                 (f"{fmt_rate(p.get('env_steps_per_s_min'))} - "
                  f"{fmt_rate(p.get('env_steps_per_s_max'))}"),
                 _ms(p.get("ms_per_step")), _kib(p.get("peak_bytes_per_env")),
                 _kib(p.get("compiled_bytes_per_env")), _s(p.get("compile_s")), _status(p)]
                for p in sec["env"]["points"]]
        parts += ["## Env steps/s (full NavEnv.step, arena random)", "",
                  (f"lax.scan of {settings['scan_steps']} steps per call, median of "
                   f"{settings['repeats']} repeats."), "",
                  _md_table(["backend", "num_envs", "env steps/s", "min - max", "ms/step",
                             "peak KiB/env", "compiled KiB/env", "compile s", "status"], rows), ""]
    if "stages" in sec:
        rows = []
        stages = sec["stages"]["stages"]
        for name in sorted(stages, key=lambda k: (STAGE_ORDER + [k]).index(k)):
            r = stages[name]
            share = r.get("share_of_full_step") or {}
            share_txt = ", ".join(f"{b} {100 * s:.0f} %" for b, s in share.items() if s is not None)
            rows.append([name, fmt_rate(r.get("env_steps_per_s")), _ms(r.get("ms_per_step")),
                         share_txt or "-", _s(r.get("compile_s")), _status(r), r["what"]])
        parts += [f"## Stages at num_envs = {sec['stages']['num_envs']}", "",
                  _md_table(["stage", "env steps/s", "ms/step", "of full step", "compile s",
                             "status", "what"], rows), ""]
    if "ppo" in sec or "brax" in sec:
        names = list(dict.fromkeys([*sec.get("ppo", {}).get("presets", {}),
                                    *sec.get("brax", {}).get("presets", {})]))
        rows = []
        for name in names:
            p = sec.get("ppo", {}).get("presets", {}).get(name, {})
            b = sec.get("brax", {}).get("presets", {}).get(name, {})
            ppo_cfg = p.get("config", {}).get("ppo", {})
            over = p.get("overrides") or b.get("overrides") or {}
            ratio = b.get("ratio_mjxnav_over_brax")
            rows.append([
                name, str(ppo_cfg.get("num_envs", "-")), str(ppo_cfg.get("unroll_length", "-")),
                str(p.get("config", {}).get("env", {}).get("backend", "-")),
                fmt_rate(p.get("steps_per_s")), _s(p.get("compile_s")),
                fmt_rate(b.get("steps_per_s")), _s(b.get("compile_s")),
                "-" if ratio is None else f"{ratio:.2f}",
                f"{_status(p) if p else '-'} / {_status(b) if b else '-'}",
                ", ".join(f"{k}={val}" for k, val in over.items()) or "-"])
        parts += ["## PPO training steps/s (steady state) and compile", "",
                  _md_table(["preset", "num_envs", "unroll", "backend", "mjxnav steps/s",
                             "mjxnav compile s", "brax steps/s", "brax compile s",
                             "mjxnav / brax", "status", "overrides"], rows), ""]
    if "members" in sec:
        m = sec["members"]
        rows = [[str(p["members"]), str(p["envs_per_member"]), str(p["members"] * p["envs_per_member"]),
                 fmt_rate(p.get("members_steps_per_s")), _s(p.get("members_compile_s")),
                 fmt_rate(p.get("single_steps_per_s")), _s(p.get("single_compile_s")),
                 "-" if p.get("ratio_members_over_single") is None
                 else f"{p['ratio_members_over_single']:.2f}", _status(p)]
                for p in m["points"]]
        parts += [f"## Sweep members: N x E envs in one vmapped program vs one run of N * E envs "
                  f"(preset {m['preset']})", "",
                  _md_table(["N members", "E envs each", "N * E", "members steps/s",
                             "members compile s", "one run steps/s", "one run compile s",
                             "members / one run", "status"], rows), ""]
    if "encoders" in sec:
        e = sec["encoders"]
        rows = []
        for name, r in e["encoders"].items():
            ppo_cfg = r.get("config", {}).get("ppo", {})
            pooling = f"sectors of {ppo_cfg.get('pool_beams', '-')} beams"
            conv = (f"channels {tuple(ppo_cfg.get('conv_channels', ()))}, kernels "
                    f"{tuple(ppo_cfg.get('conv_kernels', ()))}, "
                    f"strides {tuple(ppo_cfg.get('conv_strides', ()))}")
            stack = {"mlp": "-", "minpool": pooling, "convpool": f"{pooling}; {conv}"}.get(name, conv)
            rows.append([name, stack, str(ppo_cfg.get("num_envs", "-")), fmt_rate(r.get("steps_per_s")),
                         _s(r.get("compile_s")), _status(r)])
        ratios = []
        for name in e["encoders"]:
            if name != "mlp":
                ratio = e.get(f"ratio_{name}_over_mlp")
                ratios.append(f"{name} / mlp: {'-' if ratio is None else f'{ratio:.2f}'}")
        parts += [f"## LiDAR encoders: PPO training steps/s against the MLP (preset {e['preset']})", "",
                  _md_table(["encoder", "conv stack or pooling", "num_envs", "steps/s", "compile s",
                             "status"], rows), "", "; ".join(ratios), ""]
    if "scaling" in sec:
        s = sec["scaling"]
        rows = [["lidar.scan", "-", str(r["primitives"]), str(r["beams"]), r.get("slots", "-"),
                 fmt_rate(r.get("env_steps_per_s")), _ms(r.get("ms_per_step")), _status(r)]
                for r in s["lidar"]]
        rows += [["NavEnv.step", r.get("backend", "-"), str(r["primitives"]),
                  str(r.get("beams", "-")), r.get("slots", "-"),
                  fmt_rate(r.get("env_steps_per_s")), _ms(r.get("ms_per_step")), _status(r)]
                 for r in s["env_step"]]
        parts += [f"## Scaling with scene complexity at num_envs = {s['num_envs']}", "",
                  _md_table(["what", "backend", "primitives", "beams", "slots",
                             "per s (scans or env steps)", "ms/step", "status"], rows), ""]
    for name in ("mjx_variants", "time_to_success"):  # sections that render their own table
        if sec.get(name, {}).get("markdown"):
            parts += [sec[name]["markdown"], ""]
    if "dynamic" in sec:
        from benchmarks.dynamic import markdown as dynamic_markdown  # it imports this module

        parts += dynamic_markdown(sec["dynamic"], _md_table)
    if data.get("errors"):
        parts += ["## Section errors", ""]
        parts += [f"- {k}: {str(e).splitlines()[0]}" for k, e in data["errors"].items()]
        parts.append("")
    return "\n".join(parts)
