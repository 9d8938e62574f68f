"""Throughput of mjxnav on whatever device JAX finds (`python -m mjxnav.bench`).

Five sections, each a function returning a JSON-ready dict, all in one process and one run so
that their ratios compare like with like (benchmarks/README.md explains every number):

- `env_section`: `NavEnv.step` (physics 20 substeps, controller, LiDAR, reward, auto-reset),
  vmapped over num_envs and run as a jitted `lax.scan` of `scan_steps` steps, for each backend
  and num_envs of the sweep; env steps/s, ms per batched step, device memory per environment.
- `stages_section`: each stage of the step alone at one num_envs (physics, controller, control
  period, LiDAR, layout sampling, reset, reward and collision, the step without the vehicle,
  the full step), with the same harness.
- `ppo_section`: `ppo.make_train(config, NavEnv(config.env))` end to end on presets: the first
  `train_chunk` call (compile + run) and steady-state steps/s over the following chunks.
- `brax_section`: `brax.training.agents.ppo.train` on the same NavEnv at matched settings, timed
  from its progress callbacks, beside mjxnav's figure for the same preset.
- `scaling_section`: the LiDAR scan and the full env step as obstacle slots and beams grow.

Every measurement: build and compile first (compile time recorded apart), run once more to warm
up, then `repeats` timed repeats of back-to-back calls ending in `jax.block_until_ready`;
the median and the min-max spread are reported. One env step is one 0.02 s control period.

The JSON (and a markdown table beside it) is rewritten atomically after every measured point,
so a run cut off by a time limit keeps what it measured; `status` says "complete" at the end.
`--budget-s` shares the run's time among the sections and skips the points left when one runs
late.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import functools
import itertools
import json
import math
import os
import re
import socket
import statistics
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Wrapper

from mjxnav import arena, checkpoint, lidar, rewards
from mjxnav.config import ArenaConfig, EnvConfig, LidarConfig, TrainConfig, preset, to_dict
from mjxnav.config import validate as validate_config
from mjxnav.env import NavEnv
from mjxnav.quadrotor import Quadrotor

SECTIONS = ("env", "stages", "ppo", "brax", "scaling")
"""Section names, in the order a run measures them."""

SECTION_WEIGHTS = {"env": 3.0, "stages": 1.5, "ppo": 2.0, "brax": 2.0, "scaling": 1.0}
"""Relative share of the time budget of each section (about 2.7, 1.3, 1.8, 1.8, 0.9 min of 9)."""

SCHEMA = 1
"""Version of the result JSON layout."""


# ------------------------------------------------------------------------------- settings


@dataclass(frozen=True)
class Settings:
    """What a benchmark run measures; `default_settings` picks them per device and --quick."""

    sweep_num_envs: tuple[int, ...]
    """num_envs of the env sweep, measured in increasing order."""
    stage_num_envs: int
    """num_envs of every stage measurement."""
    scaling_num_envs: int
    """num_envs of the scaling measurements."""
    backends: tuple[str, ...]
    """Physics backends measured ("rigid" before "mjx": see `env_section` on memory)."""
    scan_steps: int
    """Env steps (control periods) per jitted lax.scan call."""
    repeats: int
    """Timed repeats of each measurement; the median and min-max are reported."""
    min_repeat_s: float
    """Least wall time of one repeat: calls are chained until it is reached."""
    presets: tuple[str, ...]
    """Training presets of the ppo and brax sections."""
    train_chunks: int
    """Steady-state chunks (mjxnav) or epochs (brax) timed after those that compile (mjxnav's
    first chunk, brax's first two epochs)."""
    lidar_primitives: tuple[int, ...]
    """Obstacle slots (walls + cylinders) of the LiDAR scaling rows."""
    env_primitives: tuple[int, ...]
    """Obstacle slots of the env-step scaling rows (ArenaConfig allows at least 6 + 2)."""
    beams: tuple[int, ...]
    """Beam counts of the scaling rows."""
    budget_s: float
    """Wall-time budget of the whole run, shared among the sections by SECTION_WEIGHTS."""
    quick: bool
    """Tiny sizes for tests and CPU smoke runs."""
    cpu_scaled: bool
    """Presets' num_envs and iterations_per_chunk scaled down (no accelerator)."""


def default_settings(platform: str, quick: bool = False) -> Settings:
    """Defaults for a JAX platform ("gpu", "cpu", ...), or tiny ones with quick."""
    common = {"backends": ("rigid", "mjx"), "presets": ("gpu", "paper"), "beams": (417, 1081),
                  "lidar_primitives": (0, 8, 16, 32), "env_primitives": (8, 16, 32), "quick": quick}
    if quick:
        return Settings(sweep_num_envs=(16, 32), stage_num_envs=16, scaling_num_envs=16,
                        scan_steps=2, repeats=3, min_repeat_s=0.05, train_chunks=1,
                        budget_s=1800.0, cpu_scaled=True,
                        **{**common, "lidar_primitives": (0, 8, 32), "env_primitives": (8, 32)})
    if platform == "cpu":
        return Settings(sweep_num_envs=(64, 256, 1024), stage_num_envs=256, scaling_num_envs=256,
                        scan_steps=10, repeats=3, min_repeat_s=0.2, train_chunks=2,
                        budget_s=3600.0, cpu_scaled=True, **common)
    return Settings(sweep_num_envs=(4096, 16384, 65536, 131072), stage_num_envs=65536,
                    scaling_num_envs=65536, scan_steps=20, repeats=5, min_repeat_s=0.3,
                    train_chunks=3, budget_s=540.0, cpu_scaled=False, **common)


# --------------------------------------------------------------------------- run plumbing


class Clock:
    """Elapsed time of the run and the deadline of the section being measured.

    A section's share is the time left times its weight over the weights of the sections
    still to come, so time a section leaves unused passes on to the next ones.
    """

    def __init__(self, budget_s: float, sections: tuple[str, ...]):
        self.t0 = time.perf_counter()
        self.budget_s = budget_s
        self._weights = {s: SECTION_WEIGHTS[s] for s in sections}
        self.deadline = self.t0 + budget_s

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def start(self, section: str) -> float:
        """Open a section; returns its share in seconds."""
        left = self.budget_s - self.elapsed()
        share = max(left, 0.0) * self._weights[section] / sum(self._weights.values())
        del self._weights[section]
        self.deadline = time.perf_counter() + share
        return share

    def late(self) -> bool:
        """Whether the current section (or the whole run) is past its time."""
        now = time.perf_counter()
        return now > self.deadline or now > self.t0 + self.budget_s


def log(clock: Clock | None, message: str) -> None:
    """A progress line, flushed so that a run cut off by a time limit still shows it."""
    stamp = f"[{clock.elapsed():7.1f} s] " if clock else ""
    print(f"{stamp}{message}", flush=True)


def _finite(x):
    """JSON-safe: numpy scalars to Python, NaN and inf to None, recursively."""
    if isinstance(x, dict):
        return {str(k): _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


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
            "command": ["python", "-m", "mjxnav.bench", *argv],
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
        text = json.dumps(_finite(self.data), indent=2, sort_keys=True) + "\n"
        checkpoint.atomic_write(self.json_path, text.encode())
        # Rendered from the JSON as written, so that the two files always agree.
        checkpoint.atomic_write(self.md_path, render_markdown(json.loads(text)).encode())


# --------------------------------------------------------------------------------- timing


def _memory_stats() -> dict | None:
    """Allocator statistics of the first device, or None where the backend keeps none (CPU)."""
    try:
        return jax.devices()[0].memory_stats()
    except Exception:  # noqa: BLE001 - some backends raise instead of returning None
        return None


def _compiled_bytes(compiled) -> int | None:
    """Device bytes XLA plans for one call: arguments + outputs - donated aliases + temporaries."""
    try:
        m = compiled.memory_analysis()
        return int(m.argument_size_in_bytes + m.output_size_in_bytes - m.alias_size_in_bytes
                   + m.temp_size_in_bytes)
    except Exception:  # noqa: BLE001 - not every backend implements it
        return None


def is_out_of_memory(error: BaseException) -> bool:
    """Whether an exception is XLA's resource-exhausted / out-of-memory error."""
    text = f"{type(error).__name__}: {error}"
    return "RESOURCE_EXHAUSTED" in text or "out of memory" in text.lower()


def _distinct(tree):
    """The tree with every leaf in a buffer of its own, so that it can be donated."""
    return jax.tree.map(lambda x: jnp.array(x, copy=True), tree)


def time_scan(body: Callable, carry, xs=None, *, steps: int, repeats: int,
              min_repeat_s: float = 0.0, copy_carry: bool = True) -> tuple[dict, Any]:
    """Time `body(carry, x) -> carry` run `steps` times in one jitted lax.scan.

    The carry threads every step's output into the next step's input, so no step is loop-
    invariant and none can be hoisted or dropped; xs (leading axis `steps`) feeds fresh
    per-step inputs and is reused by every call. Compile (trace + lower + XLA) is timed apart;
    one warm-up call follows; then each of `repeats` repeats chains as many calls as it takes
    to last `min_repeat_s` (judged from a second warm-up call) and blocks at its end.
    On accelerators the carry is donated: a copy of it unless `copy_carry` is False, when the
    caller's buffers are consumed (so that they do not occupy memory during the measurement).

    Returns ({compile_s, step_s_median, step_s_min, step_s_max, step_s_all, calls_per_repeat,
    scan_steps, compiled_bytes}, final carry); step_s is wall time per step of the whole batch.
    """
    def run(c, x):
        return jax.lax.scan(lambda c_, x_: (body(c_, x_), None), c, x, length=steps)[0]

    donate = jax.default_backend() != "cpu"
    jitted = jax.jit(run, donate_argnums=(0,) if donate else ())
    if donate and copy_carry:
        carry = _distinct(carry)
    jax.block_until_ready(carry)
    t = time.perf_counter()
    compiled = jitted.lower(carry, xs).compile()
    compile_s = time.perf_counter() - t
    carry = jax.block_until_ready(compiled(carry, xs))
    t = time.perf_counter()
    carry = jax.block_until_ready(compiled(carry, xs))
    warm_s = time.perf_counter() - t
    calls = max(1, math.ceil(min_repeat_s / max(warm_s, 1e-9)))
    per_step = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(calls):
            carry = compiled(carry, xs)
        jax.block_until_ready(carry)
        per_step.append((time.perf_counter() - t) / (calls * steps))
    return {
        "compile_s": compile_s,
        "step_s_median": statistics.median(per_step),
        "step_s_min": min(per_step),
        "step_s_max": max(per_step),
        "step_s_all": per_step,
        "calls_per_repeat": calls,
        "scan_steps": steps,
        "compiled_bytes": _compiled_bytes(compiled),
    }, carry


def _rates(timing: dict, num_envs: int) -> dict:
    """Per-environment rates of a timing: env steps/s (median, min, max) and ms per step."""
    return {
        "env_steps_per_s": num_envs / timing["step_s_median"],
        "env_steps_per_s_min": num_envs / timing["step_s_max"],
        "env_steps_per_s_max": num_envs / timing["step_s_min"],
        "ms_per_step": 1e3 * timing["step_s_median"],
        "ms_per_step_min": 1e3 * timing["step_s_min"],
        "ms_per_step_max": 1e3 * timing["step_s_max"],
    }


def _measure(body, carry, xs, num_envs: int, settings: Settings, steps: int | None = None,
             memory_base: dict | None = None, copy_carry: bool = True) -> dict:
    """time_scan plus per-environment rates and memory, as one JSON-ready record.

    Peak memory: the allocator's peak is process-wide and cannot be reset, so it is reported
    only when this measurement raised it; per environment it is (peak - bytes in use before
    the measurement's inputs were built) / num_envs. Where it did not rise (an earlier
    measurement needed more) or the backend keeps no statistics, it is None; the compiled
    plan's bytes per environment are reported regardless.
    """
    timing, carry = time_scan(body, carry, xs, steps=steps or settings.scan_steps,
                              repeats=settings.repeats, min_repeat_s=settings.min_repeat_s,
                              copy_carry=copy_carry)
    del carry
    after = _memory_stats()
    record = {"status": "ok", "num_envs": num_envs, **_rates(timing, num_envs), **timing}
    record["compiled_bytes_per_env"] = (None if timing["compiled_bytes"] is None
                                        else timing["compiled_bytes"] / num_envs)
    peak = None
    if memory_base is not None and after is not None:
        raised = after.get("peak_bytes_in_use", 0) > memory_base.get("peak_bytes_in_use", 0)
        if raised:
            peak = (after["peak_bytes_in_use"] - memory_base.get("bytes_in_use", 0)) / num_envs
        record["peak_raised"] = raised
    record["peak_bytes_per_env"] = peak
    return record


def _guarded(clock: Clock, label: str, fn: Callable[..., dict], *args) -> dict:
    """fn(*args), one measurement, with an out-of-memory or other failure turned into a record."""
    try:
        return fn(*args)
    except Exception as e:  # noqa: BLE001 - a failed point must not end the run
        status = "oom" if is_out_of_memory(e) else "error"
        log(clock, f"{label}: {status}: {type(e).__name__}: {str(e).splitlines()[0][:300]}")
        return {"status": status, "error": f"{type(e).__name__}: {str(e)[:2000]}"}


def _skipped(reason: str) -> dict:
    return {"status": "skipped", "reason": reason}


def _strong(tree):
    """Leaves cast to their own dtype (no weak types, which would recompile a scan)."""
    return jax.tree.map(
        lambda x: x if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x.astype(x.dtype), tree)


def _fmt_rate(x) -> str:
    if x is None:
        return "-"
    for scale, unit in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if abs(x) >= scale:
            return f"{x / scale:.3g} {unit}"
    return f"{x:.3g}"


# ------------------------------------------------------------------------------- the env


def env_config(backend: str, arena_config: ArenaConfig | None = None,
               num_beams: int = 417) -> EnvConfig:
    """The benchmarked environment: arena "random", defaults elsewhere."""
    return EnvConfig(arena="random", backend=backend,
                     arena_config=arena_config or ArenaConfig(),
                     lidar=LidarConfig(num_beams=num_beams))


@functools.cache
def make_env(config: EnvConfig) -> NavEnv:
    """One NavEnv per configuration for the whole run, so that its jitted reset compiles once."""
    return NavEnv(config)


RESET_CHUNK = 4096
"""Batches that are multiples of this are reset in chunks of it: one compilation serves all."""


@functools.cache
def _jitted_reset(env: NavEnv) -> Callable:
    return jax.jit(lambda keys: _strong(jax.vmap(env.reset)(keys)))


@jax.jit
def _concatenate(parts):
    return jax.tree.map(lambda *xs: jnp.concatenate(xs), *parts)


def reset_batch(env: NavEnv, num_envs: int, key: jax.Array):
    """(batched State (num_envs, ...) from num_envs random resets, seconds it took including
    any compilation). Environment i gets the same key as in one vmapped reset of them all."""
    t = time.perf_counter()
    keys = jax.random.split(key, num_envs)
    reset = _jitted_reset(env)
    if num_envs > RESET_CHUNK and num_envs % RESET_CHUNK == 0:
        chunks = keys.reshape(num_envs // RESET_CHUNK, RESET_CHUNK, *keys.shape[1:])
        state = _concatenate([reset(chunk) for chunk in chunks])
    else:
        state = reset(keys)
    state = jax.block_until_ready(state)
    return state, time.perf_counter() - t


def _random_actions(key: jax.Array, steps: int, num_envs: int) -> jax.Array:
    """(steps, num_envs, 2) actions uniform in [-1, 1]."""
    return jax.random.uniform(key, (steps, num_envs, 2), minval=-1.0, maxval=1.0)


def measure_env_step(env: NavEnv, num_envs: int, settings: Settings, key: jax.Array) -> dict:
    """The full `NavEnv.step`, vmapped, under random actions, after a random reset."""
    base = _memory_stats()
    k_reset, k_act = jax.random.split(key)
    state, reset_s = reset_batch(env, num_envs, k_reset)
    actions = _random_actions(k_act, settings.scan_steps, num_envs)
    step = jax.vmap(env.step)
    record = _measure(lambda s, a: _strong(step(s, a)), state, actions, num_envs, settings,
                      memory_base=base, copy_carry=False)
    record["reset_s"] = reset_s
    return record


def env_section(settings: Settings, clock: Clock, report: Report, key: jax.Array) -> dict:
    """Env steps/s of the full NavEnv.step over the num_envs sweep, per backend.

    Points run in increasing num_envs, the rigid backend before mjx at each size, so that
    (rigid needing less memory per environment) each point most likely raises the process's
    peak and its peak memory can be read. An out-of-memory error ends that backend's sweep.
    """
    backends = [b for b in ("rigid", "mjx") if b in settings.backends]
    out = {
        "what": "NavEnv.step (20 physics substeps + controller + LiDAR + reward + auto-reset), "
                "jax.vmap over num_envs, lax.scan of scan_steps steps per jitted call, random "
                "actions in [-1, 1], arena 'random'",
        "config": {b: to_dict(env_config(b)) for b in backends},
        "points": [],
    }
    report.data["sections"]["env"] = out
    envs = {b: make_env(env_config(b)) for b in backends}
    stopped: dict[str, str] = {}
    for n in sorted(settings.sweep_num_envs):
        for backend in backends:
            label = f"env {backend} num_envs={n}"
            if backend in stopped:
                point = _skipped(stopped[backend])
            elif clock.late():
                point = _skipped("time budget")
            else:
                point = _guarded(clock, label, measure_env_step, envs[backend], n, settings,
                                 jax.random.fold_in(key, n))
                if point["status"] == "oom":
                    stopped[backend] = f"out of memory at num_envs={n}"
            point = {"backend": backend, "num_envs": n, **point}
            out["points"].append(point)
            if point["status"] == "ok":
                peak = point["peak_bytes_per_env"]
                log(clock, f"{label}: {_fmt_rate(point['env_steps_per_s'])} steps/s, "
                           f"{point['ms_per_step']:.3f} ms/step, compile {point['compile_s']:.1f} s"
                           + (f", peak {peak / 1024:.1f} KiB/env" if peak else ""))
            report.save(clock)
    return out


# ------------------------------------------------------------------------------ the stages


class _FrozenQuadrotor(Quadrotor):
    """physics_step is the identity: control_period then runs only the controller's loops, on
    the production schedule (velocity 50 Hz, attitude 250 Hz, rate and mixer 1 kHz)."""

    def physics_step(self, state, rotor_cmd, model=None):
        return state


class _HoveringQuadrotor(Quadrotor):
    """control_period leaves vehicle and controller as they are."""

    def control_period(self, state, ctrl_state, velocity_cmd, model=None):
        return state, ctrl_state


class _StaticVehicleEnv(NavEnv):
    """NavEnv whose vehicle does not move: its step is everything but physics and controller
    (LiDAR, observation, reward, collision, episode bookkeeping, the auto-reset draw)."""

    def __init__(self, config: EnvConfig):
        super().__init__(config)
        self.vehicle = _HoveringQuadrotor(self.vehicle.mj_model, config)


def _substeps(vehicle: Quadrotor, step: Callable) -> Callable:
    """phys -> phys after vehicle.substeps applications of step (a lax.scan)."""
    def run(phys):
        return jax.lax.scan(lambda p, _: (step(p), None), phys, None, length=vehicle.substeps)[0]
    return run


def stage_bodies(settings: Settings, key: jax.Array) -> dict[str, tuple]:
    """name -> (backend or None, description, builder); builder() -> (body, carry, xs).

    Builders run lazily so that only measured stages allocate their inputs.
    """
    n = settings.stage_num_envs
    envs = {b: make_env(env_config(b)) for b in settings.backends}
    any_env = next(iter(envs.values()))
    cfg = any_env.config
    k_reset, k_cmd, k_yaw, k_act, k_vel, k_keys = jax.random.split(key, 6)
    states: dict[str, Any] = {}

    def state_of(backend):
        if backend not in states:
            states[backend] = reset_batch(envs[backend], n, k_reset)[0]
        return states[backend]

    def commands():
        return _random_actions(k_act, settings.scan_steps, n) * cfg.max_speed_cmd_mps

    def physics(backend, per_env_model=False):
        def build():
            env = envs[backend]
            vehicle = env.vehicle
            st = state_of(backend)
            hover = vehicle.params.hover_thrust_n()
            cmd = hover * (1.0 + 0.02 * jax.random.normal(k_cmd, (n, 4)))

            def one(phys, rotor_cmd, layout):
                model = (arena.write_geoms(vehicle.mjx_model, layout, env.geom_ids,
                                           env.config.arena_config) if per_env_model else None)
                return _substeps(vehicle, lambda p: vehicle.physics_step(p, rotor_cmd, model))(phys)

            def body(carry, _):
                phys, rotor_cmd, layout = carry
                return jax.vmap(one)(phys, rotor_cmd, layout), rotor_cmd, layout

            return body, (st.pipeline_state, cmd, st.info["layout"]), None
        return build

    def controller():
        env = envs.get("rigid", any_env)
        frozen = _FrozenQuadrotor(env.vehicle.mj_model, dataclasses.replace(env.config,
                                                                             backend="rigid"))
        st = state_of("rigid" if "rigid" in envs else next(iter(envs)))
        phys0 = jax.jit(jax.vmap(frozen.init))(
            jnp.concatenate([st.info["layout"].start, jnp.ones((n, 1))], axis=-1),
            jax.random.uniform(k_yaw, (n,), minval=-np.pi, maxval=np.pi))[0]

        def body(carry, command):
            phys, ctrl = carry
            return jax.vmap(frozen.control_period)(phys, ctrl, command)

        return body, (phys0, st.info["ctrl"]), commands()

    def control_period(backend):
        def build():
            env = envs[backend]
            vehicle = env.vehicle
            st = state_of(backend)

            def one(phys, ctrl, command, layout):
                model = (arena.write_geoms(vehicle.mjx_model, layout, env.geom_ids,
                                           env.config.arena_config) if backend == "mjx" else None)
                return vehicle.control_period(phys, ctrl, command, model)

            def body(carry, command):
                phys, ctrl, layout = carry
                phys, ctrl = jax.vmap(one)(phys, ctrl, command, layout)
                return phys, ctrl, layout

            return body, (st.pipeline_state, st.info["ctrl"], st.info["layout"]), commands()
        return build

    def lidar_scan():
        st = state_of(next(iter(envs)))
        xy = st.info["prev_xy"]
        yaw = jax.random.uniform(k_yaw, (n,), minval=-np.pi, maxval=np.pi)
        scan = jax.vmap(lambda lay, p, y: lidar.scan(lay, p, y, cfg.lidar))

        def body(carry, _):
            layout, p, y = carry
            ranges = scan(layout, p, y)
            return layout, p + 1e-6 * ranges[:, :2], y + 0.01

        return body, (st.info["layout"], xy, yaw), None

    def layout_sampling():
        sample = jax.vmap(arena.sampler(cfg.arena, cfg.arena_config))
        keys = jax.random.split(k_keys, n)

        def body(carry, _):
            keys_, _layout = carry
            keys_ = jax.vmap(lambda k: jax.random.split(k)[0])(keys_)
            return keys_, sample(keys_)

        return body, (keys, jax.jit(sample)(keys)), None

    def env_reset():
        env = any_env
        reset = jax.vmap(env.reset)

        def body(carry, _):
            keys_, _state = carry
            keys_ = jax.vmap(lambda k: jax.random.split(k)[0])(keys_)
            return keys_, _strong(reset(keys_))

        return body, (jax.random.split(k_keys, n), reset_batch(env, n, k_keys)[0]), None

    def reward_and_collision():
        st = state_of(next(iter(envs)))
        radius = cfg.arena_config.vehicle_radius_m
        velocity = 2.0 * jax.random.normal(k_vel, (n, 2))

        def one(layout, xy, prev_xy, prev_velocity, velocity_):
            dist = jnp.linalg.norm(layout.goal - xy)
            prev_dist = jnp.linalg.norm(layout.goal - prev_xy)
            clearance = arena.distance_to_obstacles(layout, xy) - radius
            collided = (clearance < 0) | ~arena.in_bounds(layout, xy)
            terms = rewards.reward_terms(
                cfg.reward, prev_dist_m=prev_dist, dist_m=dist, velocity_xy=velocity_,
                prev_velocity_xy=prev_velocity, entered_first=dist < cfg.goal_radius_m,
                left=jnp.zeros((), bool), collided=collided, timed_out_unreached=collided)
            return sum(terms.values())

        def body(carry, _):
            layout, xy, prev_xy, prev_velocity, velocity_ = carry
            reward = jax.vmap(one)(layout, xy, prev_xy, prev_velocity, velocity_)
            next_xy = xy + cfg.control_period_s * velocity_ + 1e-9 * reward[:, None]
            return layout, next_xy, xy, velocity_, prev_velocity

        return body, (st.info["layout"], st.info["prev_xy"], st.info["prev_xy"] + 0.01,
                      velocity[::-1], velocity), None

    def env_step(build_env, backend):
        def build():
            env = build_env()
            st = reset_batch(env, n, k_reset)[0] if backend is None else state_of(backend)
            step = jax.vmap(env.step)
            return (lambda s, a: _strong(step(s, a))), st, _random_actions(
                k_act, settings.scan_steps, n)
        return build

    bodies = {}
    for backend in envs:
        bodies[f"env_step_{backend}"] = (
            backend, "the full NavEnv.step", env_step(lambda b=backend: envs[b], backend))
    if "mjx" in envs:
        bodies["mjx_physics"] = (
            "mjx", "20 x mjx.step with fixed per-env rotor commands (hover +- 2 %), shared model",
            physics("mjx"))
    if "rigid" in envs:
        bodies["rigid_physics"] = (
            "rigid", "20 x quadrotor.rigid_step with fixed per-env rotor commands",
            physics("rigid"))
    for backend in envs:
        bodies[f"control_period_{backend}"] = (
            backend, "Quadrotor.control_period: 20 substeps of controller + physics"
            + (" (per-env model)" if backend == "mjx" else ""), control_period(backend))
    bodies["controller"] = (
        None, ("Quadrotor.control_period with the physics step replaced by the identity: the "
               "velocity (x1), attitude (x5), rate + mixer (x20) loops on frozen kinematics"),
        controller)
    bodies["lidar_scan"] = (
        None, (f"lidar.scan, {cfg.lidar.num_beams} beams vs {cfg.arena_config.max_walls} walls "
               f"+ {cfg.arena_config.max_cylinders} cylinders, random layouts and headings"),
        lidar_scan)
    bodies["env_step_static_vehicle"] = (
        None, ("NavEnv.step with control_period replaced by the identity (rigid state): LiDAR, "
               "observation, reward, collision, bookkeeping, auto-reset draw"),
        env_step(lambda: _StaticVehicleEnv(env_config("rigid")), None))
    bodies["layout_sampling"] = (
        None, f"arena.sampler('{cfg.arena}') draw of a fresh layout (the auto-reset's arena draw)",
        layout_sampling)
    bodies["env_reset"] = (
        None, "NavEnv.reset: layout draw + vehicle/controller init + LiDAR scan + observation",
        env_reset)
    bodies["reward_and_collision"] = (
        None, "distance to goal, arena.distance_to_obstacles, in_bounds, rewards.reward_terms",
        reward_and_collision)
    if "mjx" in envs:
        bodies["mjx_physics_per_env_model"] = (
            "mjx", ("20 x mjx.step as mjx_physics, on each env's model (arena.write_geoms per "
                    "env, as NavEnv.step does)"), physics("mjx", per_env_model=True))
    return bodies


def _env_point(report: Report, backend: str, num_envs: int, config: EnvConfig) -> dict | None:
    """The env section's ok record of this backend, num_envs and configuration, if measured."""
    env = report.data["sections"].get("env", {})
    if env.get("config", {}).get(backend) != to_dict(config):
        return None
    for point in env.get("points", []):
        if (point["backend"], point["num_envs"], point["status"]) == (backend, num_envs, "ok"):
            return {k: v for k, v in point.items() if k != "backend"}
    return None


def _measure_stage(build: Callable, num_envs: int, settings: Settings) -> dict:
    body, carry, xs = build()
    return _measure(body, carry, xs, num_envs, settings)


def stages_section(settings: Settings, clock: Clock, report: Report, key: jax.Array) -> dict:
    """Each stage of the env step alone at settings.stage_num_envs, with the env harness."""
    n = settings.stage_num_envs
    out = {"what": "each stage alone, jax.vmap over num_envs, lax.scan of scan_steps calls",
           "num_envs": n, "config": {b: to_dict(env_config(b)) for b in settings.backends},
           "stages": {}}
    report.data["sections"]["stages"] = out
    for name, (backend, what, build) in stage_bodies(settings, key).items():
        reused = (_env_point(report, backend, n, env_config(backend))
                  if name == f"env_step_{backend}" else None)
        if reused is not None:
            record = {**reused, "reused_from": "env section (same configuration and num_envs)"}
        elif clock.late():
            record = _skipped("time budget")
        else:
            record = _guarded(clock, f"stage {name}", _measure_stage, build, n, settings)
        out["stages"][name] = {"backend": backend, "what": what, **record}
        if record["status"] == "ok":
            log(clock, f"stage {name}: {_fmt_rate(record['env_steps_per_s'])} env steps/s, "
                       f"{record['ms_per_step']:.3f} ms, compile {record['compile_s']:.1f} s")
        report.save(clock)
    full = {b: out["stages"].get(f"env_step_{b}", {}).get("ms_per_step") for b in ("mjx", "rigid")}
    for record in out["stages"].values():
        ms = record.get("ms_per_step")
        record["share_of_full_step"] = {
            b: (ms / f if ms is not None and f else None) for b, f in full.items()
            if record["backend"] in (None, b)}
    return out


# ------------------------------------------------------------------------------- training


def training_configs(settings: Settings) -> list[tuple[str, TrainConfig, dict]]:
    """(preset, TrainConfig, overrides) of the ppo and brax sections.

    Overrides: --quick shrinks every preset (16 envs, unroll 8, 2 epochs, up to 2 minibatches,
    1 iteration per chunk); without an accelerator num_envs is capped at 256 and
    iterations_per_chunk at 2; a backend not in settings.backends becomes the first listed.
    Each override is recorded by its dotted field name.
    """
    configs = []
    for name in settings.presets:
        cfg = preset(name)
        ppo_over: dict[str, Any] = {}
        top_over: dict[str, Any] = {}
        if settings.quick:
            ppo_over = {"num_envs": 16, "unroll_length": 8, "num_epochs": 2,
                            "num_minibatches": min(cfg.ppo.num_minibatches, 2)}
            top_over = {"iterations_per_chunk": 1}
        elif settings.cpu_scaled:
            if cfg.ppo.num_envs > 256:
                ppo_over["num_envs"] = 256
            if cfg.iterations_per_chunk > 2:
                top_over["iterations_per_chunk"] = 2
        env = cfg.env
        env_over = {}
        if env.backend not in settings.backends:
            env_over["backend"] = settings.backends[0]
            env = dataclasses.replace(env, backend=settings.backends[0])
        cfg = dataclasses.replace(cfg, env=env, ppo=dataclasses.replace(cfg.ppo, **ppo_over),
                                  **top_over)
        validate_config(cfg)
        overrides = {**{f"ppo.{k}": v for k, v in ppo_over.items()},
                     **{f"env.{k}": v for k, v in env_over.items()}, **top_over}
        configs.append((name, cfg, overrides))
    return configs


def measure_mjxnav_training(cfg: TrainConfig, settings: Settings, clock: Clock) -> dict:
    """ppo.make_train on NavEnv: init, the first train_chunk (compile + run), steady chunks."""
    from mjxnav import ppo

    t = time.perf_counter()
    trainer = ppo.make_train(cfg, NavEnv(cfg.env))
    state = jax.block_until_ready(trainer.init(jax.random.PRNGKey(cfg.seed)))
    init_s = time.perf_counter() - t
    t = time.perf_counter()
    state, metrics = jax.block_until_ready(trainer.train_chunk(state))
    first_s = time.perf_counter() - t
    nan = float(jnp.sum(metrics["nan"]))
    chunk_s = []
    for i in range(settings.train_chunks):
        if i > 0 and clock.late():
            break
        t = time.perf_counter()
        state, metrics = jax.block_until_ready(trainer.train_chunk(state))
        chunk_s.append(time.perf_counter() - t)
        nan += float(jnp.sum(metrics["nan"]))
    steps_per_chunk = trainer.steps_per_iteration * cfg.iterations_per_chunk
    median = statistics.median(chunk_s)
    return {
        "status": "ok",
        "steps_per_iteration": trainer.steps_per_iteration,
        "steps_per_chunk": steps_per_chunk,
        "init_s": init_s,
        "first_chunk_s": first_s,
        "compile_s": first_s - median,
        "chunk_s_all": chunk_s,
        "chunk_s_median": median,
        "steps_per_s": steps_per_chunk / median,
        "steps_per_s_min": steps_per_chunk / max(chunk_s),
        "steps_per_s_max": steps_per_chunk / min(chunk_s),
        "nan_iterations": nan,
    }


def ppo_section(settings: Settings, clock: Clock, report: Report, key: jax.Array) -> dict:
    """mjxnav's PPO end to end per preset: compile (first chunk) and steady-state steps/s."""
    out = {"what": "ppo.make_train(config, NavEnv(config.env)); compile_s = first train_chunk "
                   "call - median steady chunk; steps/s = steps per chunk / median chunk time",
           "presets": {}}
    report.data["sections"]["ppo"] = out
    for name, cfg, overrides in training_configs(settings):
        label = f"ppo {name}"
        if clock.late():
            record = _skipped("time budget")
        else:
            record = _guarded(clock, label, measure_mjxnav_training, cfg, settings, clock)
        out["presets"][name] = {"overrides": overrides, "config": to_dict(cfg), **record}
        if record["status"] == "ok":
            log(clock, f"{label}: {_fmt_rate(record['steps_per_s'])} steps/s, first chunk "
                       f"{record['first_chunk_s']:.1f} s (compile ~{record['compile_s']:.1f} s)"
                       + (f", overrides {overrides}" if overrides else ""))
        report.save(clock)
    return out


# ------------------------------------------------------------------------------------ brax


BRAX_PMAP_AXIS = "i"
"""The axis name brax's ppo.train gives its pmap (brax/training/agents/ppo/train.py,
_PMAP_AXIS_NAME)."""


def replicate_to_devices(x, devices, axis_name: str = BRAX_PMAP_AXIS):
    """`jax.device_put_replicated` as jax < 0.10 had it: each leaf stacked along a new leading
    axis of len(devices), slice i on devices[i].

    The sharding's mesh axis is named like brax's pmap axis: then the replicated training state
    brax passes to its first epoch has the sharding of the state that epoch returns, and the
    second epoch does not compile again (with jax's own version, whose mesh axis is named
    "_device_put_replicated", it does; the data are the same either way)."""
    devices = list(devices)
    if not devices:
        raise ValueError("devices must be a non-empty sequence")
    mesh = jax.sharding.Mesh(np.array(devices), (axis_name,))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(axis_name))

    def one(leaf):
        leaf = jnp.asarray(leaf)
        return jax.device_put(jnp.broadcast_to(leaf[None], (len(devices), *leaf.shape)), sharding)

    return jax.tree.map(one, x)


@contextlib.contextmanager
def device_put_replicated_shim(force: bool = False):
    """Provide `jax.device_put_replicated` (removed in jax 0.10, still called by brax 0.14.2's
    ppo.train: brax issue 671) while inside, and remove it again on the way out. Yields whether
    the shim is in place. `force` installs it even where jax still has the original (tests)."""
    original = jax.__dict__.get("device_put_replicated")
    needed = force or not hasattr(jax, "device_put_replicated")
    if needed:
        jax.device_put_replicated = replicate_to_devices
    try:
        yield needed
    finally:
        if needed:
            if original is None:
                del jax.device_put_replicated
            else:
                jax.device_put_replicated = original


class BraxEpisodeInfo(Wrapper):
    """What brax's PPO rollout reads from an env besides obs, reward and done, for an env that
    resets itself: `info["episode_done"]` and `info["episode_metrics"]` ("sum_reward",
    "length"), filled from NavEnv's own `episode/*` metrics. Nothing is reset, truncated or
    replaced (brax's EpisodeWrapper and AutoResetWrapper would). It wraps a VmapWrapper and
    hides its two keys from the inner env, whose step rebuilds info from its own keys."""

    KEYS = ("episode_done", "episode_metrics")

    @staticmethod
    def _with(state, done, episode_return, length):
        info = dict(state.info)
        info["episode_done"] = done
        info["episode_metrics"] = {"sum_reward": episode_return, "length": length}
        return state.replace(info=info)

    def reset(self, rng):
        state = self.env.reset(rng)
        zeros = jnp.zeros_like(state.reward)
        return self._with(state, zeros, zeros, zeros)

    def step(self, state, action):
        inner = state.replace(info={k: v for k, v in state.info.items() if k not in self.KEYS})
        state = self.env.step(inner, action)
        m = state.metrics
        return self._with(state, state.done, m["episode/return"], m["episode/length"])


def brax_wrap_env_fn(env, episode_length=None, action_repeat=1, randomization_fn=None):
    """brax's `wrap_env_fn`: vmap only (brax's VmapWrapper) plus BraxEpisodeInfo; NavEnv
    resets itself, so neither EpisodeWrapper nor AutoResetWrapper is applied."""
    from brax.envs.wrappers.training import VmapWrapper

    if action_repeat != 1 or randomization_fn is not None:
        raise ValueError("the benchmark runs brax without action repeat or randomization")
    return BraxEpisodeInfo(VmapWrapper(env))


def brax_train_kwargs(cfg: TrainConfig, epochs: int) -> dict:
    """brax ppo.train arguments matching cfg, running `epochs` training epochs of
    cfg.iterations_per_chunk PPO iterations each (one epoch is brax's unit between progress
    callbacks). batch_size = num_envs / num_minibatches sequences of unroll_length, so that
    one brax training step collects exactly one mjxnav iteration's batch and splits it into
    the same minibatches; num_updates_per_batch = num_epochs."""
    import functools

    import flax.linen as nn
    from brax.training.agents.ppo import networks as brax_networks

    ppo = cfg.ppo
    steps_per_epoch = ppo.num_envs * ppo.unroll_length * cfg.iterations_per_chunk
    return {
        "num_timesteps": epochs * steps_per_epoch,
        "num_evals": epochs + 1,  # brax runs num_evals - 1 training epochs
        "run_evals": False,
        "num_eval_envs": 1,
        "max_devices_per_host": 1,
        "wrap_env": True,
        "wrap_env_fn": brax_wrap_env_fn,
        "episode_length": cfg.env.episode_steps,
        "action_repeat": 1,
        "num_envs": ppo.num_envs,
        "unroll_length": ppo.unroll_length,
        "batch_size": ppo.num_envs // ppo.num_minibatches,
        "num_minibatches": ppo.num_minibatches,
        "num_updates_per_batch": ppo.num_epochs,
        "learning_rate": ppo.learning_rate,
        "entropy_cost": ppo.entropy_coef,
        "discounting": ppo.gamma,
        "gae_lambda": ppo.gae_lambda,
        "clipping_epsilon": ppo.clip_epsilon,
        "max_grad_norm": ppo.max_grad_norm if ppo.max_grad_norm > 0 else None,
        "normalize_advantage": ppo.normalize_advantages,
        "vf_loss_coefficient": ppo.value_coef,
        "normalize_observations": False,
        "reward_scaling": 1.0,
        "network_factory": functools.partial(
            brax_networks.make_ppo_networks,
            policy_hidden_layer_sizes=tuple(ppo.hidden_sizes),
            value_hidden_layer_sizes=tuple(ppo.hidden_sizes),
            activation=nn.leaky_relu),
        "seed": cfg.seed,
        "save_checkpoint_path": None,
    }


def measure_brax_training(cfg: TrainConfig, settings: Settings) -> dict:
    """brax ppo.train on NavEnv, timed by brax's own per-epoch wall time (its
    `training/walltime` increments) and by host timestamps of its progress callbacks.

    With jax's own device_put_replicated (jax < 0.10) brax compiles its pmapped training
    epoch on the first call and again on the second (seen with brax's own `fast` env too: the
    replicated state's sharding differs from the one the epoch returns; `replicate_to_devices`
    avoids it). So the first two epochs are set apart either way, and `train_chunks` steady
    epochs follow them.
    """
    from brax.training.agents.ppo import train as brax_ppo

    epochs = 2 + settings.train_chunks
    kwargs = brax_train_kwargs(cfg, epochs)
    stamps: list[tuple[float, int, float, float]] = []

    def progress(step, metrics):
        stamps.append((time.perf_counter(), int(step), float(metrics.get("training/sps", math.nan)),
                       float(metrics.get("training/walltime", math.nan))))

    env = NavEnv(cfg.env)
    with device_put_replicated_shim() as shimmed:
        t0 = time.perf_counter()
        brax_ppo.train(env, progress_fn=progress, **kwargs)
        total_s = time.perf_counter() - t0
    if len(stamps) != epochs:
        raise RuntimeError(f"expected {epochs} brax progress callbacks, got {len(stamps)}")
    walltimes = [s[3] for s in stamps]
    epoch_s = [walltimes[0]] + [b - a for a, b in itertools.pairwise(walltimes)]
    host_s = [b[0] - a[0] for a, b in itertools.pairwise(stamps[1:])]
    steady = epoch_s[2:]
    steps_per_epoch = kwargs["num_timesteps"] // epochs
    median = statistics.median(steady)
    return {
        "status": "ok",
        "shim_device_put_replicated": shimmed,
        "steps_per_epoch": steps_per_epoch,
        "env_steps_done": stamps[-1][1],
        "total_s": total_s,
        "setup_s": stamps[0][0] - t0 - epoch_s[0],
        "first_epoch_s": epoch_s[0],
        "second_epoch_s": epoch_s[1],
        "compile_s": epoch_s[0] + epoch_s[1] - 2 * median,
        "epoch_s_all": steady,
        "epoch_s_median": median,
        "steps_per_s": steps_per_epoch / median,
        "steps_per_s_min": steps_per_epoch / max(steady),
        "steps_per_s_max": steps_per_epoch / min(steady),
        "steps_per_s_host": steps_per_epoch / statistics.median(host_s),
        "brax_reported_sps": [s[2] for s in stamps[2:]],
        "matched_settings": {k: v for k, v in kwargs.items()
                             if k not in ("network_factory", "wrap_env_fn")},
        "networks": f"make_ppo_networks(policy/value hidden {tuple(cfg.ppo.hidden_sizes)}, "
                    "activation leaky_relu), tanh-normal policy",
    }


def brax_section(settings: Settings, clock: Clock, report: Report, key: jax.Array) -> dict:
    """brax's PPO on the same NavEnv beside mjxnav's, per preset; ratio = mjxnav / brax."""
    out = {"what": "brax.training.agents.ppo.train on NavEnv (VmapWrapper + BraxEpisodeInfo, "
                   "no auto-reset wrapper), matched settings; steps/s = steps per epoch / "
                   "median steady epoch time (brax's training/walltime increments; the first "
                   "two epochs compile); compile_s = first + second epoch - 2 x median steady",
           "presets": {}}
    report.data["sections"]["brax"] = out
    ours = report.data["sections"].get("ppo", {}).get("presets", {})
    for name, cfg, overrides in training_configs(settings):
        label = f"brax {name}"
        if clock.late():
            record = _skipped("time budget")
        else:
            record = _guarded(clock, label, measure_brax_training, cfg, settings)
        mine = ours.get(name, {})
        mine_sps = mine.get("steps_per_s") if mine.get("status") == "ok" else None
        brax_sps = record.get("steps_per_s")
        record["mjxnav_steps_per_s"] = mine_sps
        record["ratio_mjxnav_over_brax"] = (mine_sps / brax_sps if mine_sps and brax_sps else None)
        out["presets"][name] = {"overrides": overrides, **record}
        if record["status"] == "ok":
            ratio = record["ratio_mjxnav_over_brax"]
            log(clock, f"{label}: {_fmt_rate(brax_sps)} steps/s, first epoch "
                       f"{record['first_epoch_s']:.1f} s"
                       + (f", mjxnav/brax = {ratio:.2f}" if ratio else ""))
        report.save(clock)
    return out


# --------------------------------------------------------------------------------- scaling


def synthetic_layouts(key: jax.Array, num_envs: int, num_walls: int, num_cylinders: int,
                      valid: bool = True) -> arena.Layout:
    """num_envs random layouts with num_walls boxes and num_cylinders cylinders, all `valid`,
    scattered over a 12 m x 12 m square (cost of a scan does not depend on where they are)."""
    ks = jax.random.split(key, 6)
    w, c, n = num_walls, num_cylinders, num_envs

    def u(k, shape, lo, hi):
        return jax.random.uniform(k, shape, minval=lo, maxval=hi)

    return arena.Layout(
        wall_center=u(ks[0], (n, w, 2), -6.0, 6.0),
        wall_half=u(ks[1], (n, w, 2), 0.1, 2.0),
        wall_yaw=u(ks[2], (n, w), -np.pi, np.pi),
        wall_valid=jnp.full((n, w), valid),
        cyl_center=u(ks[3], (n, c, 2), -6.0, 6.0),
        cyl_radius=jnp.full((n, c), 0.3),
        cyl_valid=jnp.full((n, c), valid),
        start=jnp.zeros((n, 2)), start_yaw=jnp.zeros((n,)), goal=jnp.ones((n, 2)),
        bounds=jnp.tile(jnp.array([[-6.0, -6.0], [6.0, 6.0]]), (n, 1, 1)),
        gap=jnp.zeros((n, 3)), has_gap=jnp.zeros((n,), bool),
    )


def measure_scan(layouts: arena.Layout, num_beams: int, settings: Settings, key: jax.Array) -> dict:
    """lidar.scan vmapped over layouts at random poses; the pose drifts with each result."""
    n = layouts.wall_valid.shape[0]
    cfg = LidarConfig(num_beams=num_beams)
    k_xy, k_yaw = jax.random.split(key)
    xy = jax.random.uniform(k_xy, (n, 2), minval=-5.0, maxval=5.0)
    yaw = jax.random.uniform(k_yaw, (n,), minval=-np.pi, maxval=np.pi)
    scan = jax.vmap(lambda lay, p, y: lidar.scan(lay, p, y, cfg))

    def body(carry, _):
        layout, p, y = carry
        ranges = scan(layout, p, y)
        return layout, p + 1e-6 * ranges[:, :2], y + 0.01

    return _measure(body, (layouts, xy, yaw), None, n, settings)


def _split_slots(total: int) -> tuple[int, int]:
    """(walls, cylinders) of `total` env obstacle slots: at least 6 walls and 2 cylinders."""
    walls = max(6, total // 2)
    return walls, total - walls


def scan_accepts_zero_slots(num_beams: int) -> str | None:
    """None if lidar.scan traces on a layout with zero-size wall and cylinder arrays, else the
    error it raises (it reduces over the primitive axis with jnp.min, which has no identity)."""
    layout = jax.tree.map(lambda x: x[0], synthetic_layouts(jax.random.PRNGKey(0), 1, 0, 0))
    try:
        jax.eval_shape(lambda lay: lidar.scan(lay, jnp.zeros(2), jnp.zeros(()),
                                              LidarConfig(num_beams=num_beams)), layout)
    except Exception as e:  # noqa: BLE001 - the message is the record
        return f"{type(e).__name__}: {e}"
    return None


def scaling_section(settings: Settings, clock: Clock, report: Report, key: jax.Array) -> dict:
    """LiDAR and full env step cost against obstacle slots and beams.

    Env-step rows run rigid first (the cheaper compile), largest scene first; the default
    scene (8 + 8 slots, 417 beams) is taken from the env section when it measured it.
    """
    n = settings.scaling_num_envs
    out = {"what": "lidar.scan and NavEnv.step vs obstacle slots (walls + cylinders) and beams",
           "num_envs": n, "lidar": [], "env_step": []}
    report.data["sections"]["scaling"] = out
    k_lidar, k_env = jax.random.split(key)
    for prims in settings.lidar_primitives:
        for beams in settings.beams:
            label = f"scaling lidar {prims} primitives {beams} beams"
            row = {"primitives": prims, "beams": beams}
            walls, cyls = prims // 2, prims - prims // 2
            if prims == 0:
                error = scan_accepts_zero_slots(beams)
                if error is None:
                    row["slots"] = "0 walls + 0 cylinders (zero-size arrays)"
                else:
                    # The floor of the kernel: one wall and one cylinder slot, both parked.
                    walls, cyls = 1, 1
                    row["zero_size_error"] = error
                    row["slots"] = "1 wall + 1 cylinder, both invalid (parked)"
            else:
                row["slots"] = f"{walls} walls + {cyls} cylinders, all valid"
            if clock.late():
                record = _skipped("time budget")
            else:
                layouts = synthetic_layouts(k_lidar, n, walls, cyls, valid=prims > 0)
                record = _guarded(clock, label, measure_scan, layouts, beams, settings, k_lidar)
            if record["status"] == "ok":
                record["beam_primitive_tests_per_s"] = (
                    record["env_steps_per_s"] * beams * max(prims, 1))
                log(clock, f"{label}: {_fmt_rate(record['env_steps_per_s'])} scans/s")
            out["lidar"].append({**row, **record})
            report.save(clock)

    default_slots = ArenaConfig().max_walls + ArenaConfig().max_cylinders
    env_rows = [(p, 417) for p in sorted(settings.env_primitives, reverse=True)]
    if default_slots in settings.env_primitives:
        env_rows += [(default_slots, b) for b in settings.beams if b != 417]
    if 0 in settings.lidar_primitives:
        out["env_step"].append({"primitives": 0, "status": "not applicable", "reason":
            "ArenaConfig needs >= 6 wall slots (enclosure + interior wall) and >= 2 cylinder "
            "slots; the lidar rows give the 0-primitive floor"})
    for backend in [b for b in ("rigid", "mjx") if b in settings.backends]:
        for prims, beams in env_rows:
            walls, cyls = _split_slots(prims)
            arena_cfg = ArenaConfig(
                max_walls=walls, max_cylinders=cyls,
                random_num_cylinders=min(ArenaConfig().random_num_cylinders, cyls))
            config = env_config(backend, arena_cfg, beams)
            row = {"backend": backend, "primitives": prims, "beams": beams,
                   "slots": f"{walls} walls + {cyls} cylinders",
                   "random_num_cylinders": arena_cfg.random_num_cylinders}
            label = f"scaling env {backend} {prims} slots {beams} beams"
            reused = _env_point(report, backend, n, config)
            if reused is not None:
                record = {**reused, "reused_from": "env section (same configuration and num_envs)"}
            elif clock.late():
                record = _skipped("time budget")
            else:
                record = _guarded(clock, label, measure_env_step, make_env(config), n, settings,
                                  k_env)
            if record["status"] == "ok":
                log(clock, f"{label}: {_fmt_rate(record['env_steps_per_s'])} env steps/s")
            out["env_step"].append({**row, **record})
            report.save(clock)
    return out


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
        rows = [[p["backend"], str(p["num_envs"]), _fmt_rate(p.get("env_steps_per_s")),
                 (f"{_fmt_rate(p.get('env_steps_per_s_min'))} - "
                  f"{_fmt_rate(p.get('env_steps_per_s_max'))}"),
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
            rows.append([name, _fmt_rate(r.get("env_steps_per_s")), _ms(r.get("ms_per_step")),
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
                _fmt_rate(p.get("steps_per_s")), _s(p.get("compile_s")),
                _fmt_rate(b.get("steps_per_s")), _s(b.get("compile_s")),
                "-" if ratio is None else f"{ratio:.2f}",
                f"{_status(p) if p else '-'} / {_status(b) if b else '-'}",
                ", ".join(f"{k}={val}" for k, val in over.items()) or "-"])
        parts += ["## PPO training steps/s (steady state) and compile", "",
                  _md_table(["preset", "num_envs", "unroll", "backend", "mjxnav steps/s",
                             "mjxnav compile s", "brax steps/s", "brax compile s",
                             "mjxnav / brax", "status", "overrides"], rows), ""]
    if "scaling" in sec:
        s = sec["scaling"]
        rows = [["lidar.scan", "-", str(r["primitives"]), str(r["beams"]), r.get("slots", "-"),
                 _fmt_rate(r.get("env_steps_per_s")), _ms(r.get("ms_per_step")), _status(r)]
                for r in s["lidar"]]
        rows += [["NavEnv.step", r.get("backend", "-"), str(r["primitives"]),
                  str(r.get("beams", "-")), r.get("slots", "-"),
                  _fmt_rate(r.get("env_steps_per_s")), _ms(r.get("ms_per_step")), _status(r)]
                 for r in s["env_step"]]
        parts += [f"## Scaling with scene complexity at num_envs = {s['num_envs']}", "",
                  _md_table(["what", "backend", "primitives", "beams", "slots",
                             "per s (scans or env steps)", "ms/step", "status"], rows), ""]
    if data.get("errors"):
        parts += ["## Section errors", ""]
        parts += [f"- {k}: {str(e).splitlines()[0]}" for k, e in data["errors"].items()]
        parts.append("")
    return "\n".join(parts)


# ------------------------------------------------------------------------------------- CLI

SECTION_FUNCTIONS = {"env": env_section, "stages": stages_section, "ppo": ppo_section,
                     "brax": brax_section, "scaling": scaling_section}


def _int_list(text: str) -> tuple[int, ...]:
    return tuple(int(x) for x in text.split(",") if x.strip())


def _name_list(allowed):
    def parse(text: str) -> tuple[str, ...]:
        names = tuple(x.strip() for x in text.split(",") if x.strip())
        bad = [x for x in names if x not in allowed]
        if bad or not names:
            raise argparse.ArgumentTypeError(f"choose from {', '.join(allowed)} (got {text!r})")
        return names
    return parse


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    from mjxnav.config import PRESETS

    p = argparse.ArgumentParser(prog="python -m mjxnav.bench",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="benchmarks/results", help="folder of the JSON and markdown")
    p.add_argument("--sections", type=_name_list(SECTIONS), default=SECTIONS,
                   help=f"comma-separated subset of {','.join(SECTIONS)} (default all)")
    p.add_argument("--num-envs", type=_int_list, default=None, help="env sweep, e.g. 4096,16384")
    p.add_argument("--stage-num-envs", type=int, default=None, help="num_envs of the stages")
    p.add_argument("--scaling-num-envs", type=int, default=None, help="num_envs of the scaling")
    p.add_argument("--backends", type=_name_list(("mjx", "rigid")), default=None,
                   help="physics backends to measure (default mjx,rigid)")
    p.add_argument("--presets", type=_name_list(tuple(PRESETS)), default=None,
                   help="training presets of the ppo and brax sections (default gpu,paper)")
    p.add_argument("--repeats", type=int, default=None, help="timed repeats per measurement")
    p.add_argument("--scan-steps", type=int, default=None, help="env steps per jitted call")
    p.add_argument("--budget-s", type=float, default=None,
                   help="wall-time budget of the run (default 540 on an accelerator)")
    p.add_argument("--quick", action="store_true", help="tiny sizes (tests, CPU smoke runs)")
    p.add_argument("--tag", default=None, help="short name in the file names (default full/quick)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    for name in ("repeats", "scan_steps", "stage_num_envs", "scaling_num_envs"):
        value = getattr(args, name)
        if value is not None and value < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1 (got {value})")
    if args.num_envs is not None and (not args.num_envs or min(args.num_envs) < 1):
        p.error("--num-envs must list sizes >= 1")
    if args.tag is not None and not re.fullmatch(r"[A-Za-z0-9_.-]+", args.tag):
        p.error("--tag may hold letters, digits, '_', '.' and '-' only")
    if args.budget_s is not None and not (0 < args.budget_s < math.inf):  # NaN fails too
        _fail(f"--budget-s must be a finite number of seconds > 0 (got {args.budget_s})")
    return args


def _fail(message: str) -> None:
    """A one-line error and exit status 2."""
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(2)


def settings_from_args(args: argparse.Namespace) -> Settings:
    """default_settings for this device and --quick, with the CLI's overrides applied."""
    s = default_settings(jax.default_backend(), args.quick)
    over = {
        "sweep_num_envs": args.num_envs, "stage_num_envs": args.stage_num_envs,
        "scaling_num_envs": args.scaling_num_envs, "backends": args.backends,
        "presets": args.presets, "repeats": args.repeats, "scan_steps": args.scan_steps,
        "budget_s": args.budget_s,
    }
    return dataclasses.replace(s, **{k: v for k, v in over.items() if v is not None})


def run(settings: Settings, sections: tuple[str, ...], out_dir: str | Path, tag: str,
        argv: list[str], seed: int = 0) -> Report:
    """Measure `sections` in order, saving after every point; returns the finished Report."""
    sections = tuple(s for s in SECTIONS if s in sections)
    clock = Clock(settings.budget_s, sections)
    report = Report(out_dir, tag, settings, argv)
    log(clock, f"mjxnav.bench on {report.data['machine']['device_kind']} "
               f"({report.data['machine']['backend']}), sections {','.join(sections)}, budget "
               f"{settings.budget_s:.0f} s -> {report.json_path}")
    report.save(clock)
    key = jax.random.PRNGKey(seed)
    for i, name in enumerate(sections):
        share = clock.start(name)
        log(clock, f"section {name} (share {share:.0f} s)")
        try:
            SECTION_FUNCTIONS[name](settings, clock, report, jax.random.fold_in(key, i))
        except Exception:  # noqa: BLE001 - record it and go on with the next section
            report.data["errors"][name] = traceback.format_exc()
            log(clock, f"section {name} failed:\n{traceback.format_exc()}")
        report.save(clock)
    report.data["status"] = "complete"
    report.save(clock)
    return report


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; returns 0, or 1 when a section or a point failed (not for OOM)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    try:  # an unwritable --out shows now, not after the first measurement
        checkpoint.probe_writable(args.out)
    except OSError as e:
        _fail(f"--out {args.out} is not writable: {e.strerror or e}")
    settings = settings_from_args(args)
    tag = args.tag or ("quick" if args.quick else "full")
    report = run(settings, args.sections, args.out, tag, argv, args.seed)
    print(report.md_path.read_text(), flush=True)
    skipped = points_with_status(report.data, "skipped")
    if skipped:
        print(f"{len(skipped)} points skipped (time budget or out of memory); measure them in "
              f"another run with --sections and --budget-s: {', '.join(skipped)}", flush=True)
    print(f"wrote {report.json_path} and {report.md_path}", flush=True)
    return 1 if report.data["errors"] or points_with_status(report.data, "error") else 0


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


if __name__ == "__main__":
    sys.exit(main())
