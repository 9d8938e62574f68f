"""The measuring harness every section shares: what a run measures (`Settings`), its clock,
`time_scan` and the per-environment record `measure` makes of it, and the benchmarked env.

Every measurement: build and compile first (compile time recorded apart), run once more to warm
up, then `repeats` timed repeats of back-to-back calls ending in `jax.block_until_ready`;
the median and the min-max spread are reported. One env step is one 0.02 s control period.
"""

from __future__ import annotations

import functools
import math
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp

from mjxnav.config import ArenaConfig, EnvConfig, LidarConfig
from mjxnav.task.env import NavEnv

SECTIONS = ("env", "stages", "mjx_variants", "ppo", "members", "encoders", "brax", "scaling",
            "time_to_success", "dynamic")
"""Section names, in the order a run measures them."""

DEFAULT_SECTIONS = ("env", "stages", "ppo", "members", "encoders", "brax", "scaling", "dynamic")
"""What a run without --sections measures (mjx_variants and time_to_success only on request)."""

SECTION_WEIGHTS = {"env": 3.0, "stages": 1.5, "mjx_variants": 3.0, "ppo": 2.0, "members": 1.0,
                   "encoders": 1.0, "brax": 2.0, "scaling": 1.0, "time_to_success": 10.0,
                   "dynamic": 1.0}
"""Relative share of the time budget of each section (about 2.3, 1.2, 1.6, 0.8, 0.8, 1.6, 0.8 min of 9)."""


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
    member_splits: tuple[tuple[int, int], ...]
    """(N members, E envs each) of the members section, each against one run of N * E envs."""
    budget_s: float
    """Wall-time budget of the whole run, shared among the sections by SECTION_WEIGHTS."""
    quick: bool
    """Tiny sizes for tests and CPU smoke runs."""
    cpu_scaled: bool
    """Presets' num_envs and iterations_per_chunk scaled down (no accelerator)."""
    tts_preset: str = "gpu"
    """Training preset of the time_to_success section."""
    tts_seeds: tuple[int, ...] = (0, 1, 2)
    """Seeds of the time_to_success section, trained one after the other."""
    tts_args: tuple[str, ...] = ()
    """More `python -m mjxnav.train` options of the time_to_success section."""
    tts_cache: str = "warm"
    """Compile cache of the time_to_success section: warm, cold or user (its module says)."""
    mjx_variants: tuple[str, ...] = ()
    """Variants of the mjx_variants section, in order (empty: all of its VARIANTS)."""


def default_settings(platform: str, quick: bool = False) -> Settings:
    """Defaults for a JAX platform ("gpu", "cpu", ...), or tiny ones with quick."""
    common = {"backends": ("rigid", "mjx"), "presets": ("gpu", "paper"), "beams": (417, 1081),
                  "lidar_primitives": (0, 8, 16, 32), "env_primitives": (8, 16, 32), "quick": quick}
    if quick:
        return Settings(sweep_num_envs=(16, 32), stage_num_envs=16, scaling_num_envs=16,
                        scan_steps=2, repeats=3, min_repeat_s=0.05, train_chunks=1,
                        member_splits=((2, 8),),
                        budget_s=1800.0, cpu_scaled=True,
                        **{**common, "lidar_primitives": (0, 8, 32), "env_primitives": (8, 32)})
    if platform == "cpu":
        return Settings(sweep_num_envs=(64, 256, 1024), stage_num_envs=256, scaling_num_envs=256,
                        scan_steps=10, repeats=3, min_repeat_s=0.2, train_chunks=2,
                        member_splits=((4, 64), (2, 128)),
                        budget_s=3600.0, cpu_scaled=True, **common)
    return Settings(sweep_num_envs=(4096, 16384, 65536, 131072), stage_num_envs=65536,
                    scaling_num_envs=65536, scan_steps=20, repeats=5, min_repeat_s=0.3,
                    train_chunks=3, budget_s=540.0, cpu_scaled=False,
                    member_splits=((4, 4096), (8, 2048), (6, 4096)), **common)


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


def fmt_rate(x) -> str:
    """A rate with a k / M / G suffix, three significant digits; "-" for None."""
    if x is None:
        return "-"
    for scale, unit in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if abs(x) >= scale:
            return f"{x / scale:.3g} {unit}"
    return f"{x:.3g}"


# --------------------------------------------------------------------------------- timing


def memory_stats() -> dict | None:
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


def measure(body, carry, xs, num_envs: int, settings: Settings, steps: int | None = None,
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
    after = memory_stats()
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


def guarded(clock: Clock, label: str, fn: Callable[..., dict], *args) -> dict:
    """fn(*args), one measurement, with an out-of-memory or other failure turned into a record."""
    try:
        return fn(*args)
    except Exception as e:  # noqa: BLE001 - a failed point must not end the run
        status = "oom" if is_out_of_memory(e) else "error"
        log(clock, f"{label}: {status}: {type(e).__name__}: {str(e).splitlines()[0][:300]}")
        return {"status": status, "error": f"{type(e).__name__}: {str(e)[:2000]}"}


def skipped(reason: str) -> dict:
    """The record of a point not measured."""
    return {"status": "skipped", "reason": reason}


def strong(tree):
    """Leaves cast to their own dtype (no weak types, which would recompile a scan)."""
    return jax.tree.map(
        lambda x: x if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x.astype(x.dtype), tree)


# ------------------------------------------------------------------------------- the env


def env_config(backend: str, arena_config: ArenaConfig | None = None,
               num_beams: int = 417) -> EnvConfig:
    """The benchmarked environment: arena "random", defaults elsewhere."""
    return EnvConfig(scenario="random", backend=backend,
                     arena=arena_config or ArenaConfig(),
                     lidar=LidarConfig(num_beams=num_beams))


@functools.cache
def make_env(config: EnvConfig) -> NavEnv:
    """One NavEnv per configuration for the whole run, so that its jitted reset compiles once."""
    return NavEnv(config)


RESET_CHUNK = 4096
"""Batches that are multiples of this are reset in chunks of it: one compilation serves all."""


@functools.cache
def _jitted_reset(env: NavEnv) -> Callable:
    return jax.jit(lambda keys: strong(jax.vmap(env.reset)(keys)))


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


def random_actions(key: jax.Array, steps: int, num_envs: int) -> jax.Array:
    """(steps, num_envs, 2) actions uniform in [-1, 1]."""
    return jax.random.uniform(key, (steps, num_envs, 2), minval=-1.0, maxval=1.0)


def measure_env_step(env: NavEnv, num_envs: int, settings: Settings, key: jax.Array) -> dict:
    """The full `NavEnv.step`, vmapped, under random actions, after a random reset."""
    base = memory_stats()
    k_reset, k_act = jax.random.split(key)
    state, reset_s = reset_batch(env, num_envs, k_reset)
    actions = random_actions(k_act, settings.scan_steps, num_envs)
    step = jax.vmap(env.step)
    record = measure(lambda s, a: strong(step(s, a)), state, actions, num_envs, settings,
                     memory_base=base, copy_carry=False)
    record["reset_s"] = reset_s
    return record
