"""One host training loop over compiled chunks, shared by `mjxnav.train` and `mjxnav.sweep`.

    state, clock = loop.run_chunks(chunk_fn, state, loop.Schedule(num_chunks, eval_every=4),
                                   loop.Hooks(check=..., evaluate=..., log=..., checkpoint=...))

`chunk_fn(state) -> (state, metrics)` is the jitted chunk of PPO iterations (`Trainer.train_chunk`,
or `jax.jit(jax.vmap(trainer.chunk))` for a sweep's members). Per chunk the loop calls it,
brings the metrics to the host (`jax.device_get`, the one sync per chunk), times it (the first
chunk of a segment counts as compilation, the rest as steady state), then calls the hooks in
this order, each with the chunk's `Chunk`:

1. `check(chunk)`: a non-finite or diverged chunk: raise to stop the run (`train`), or keep
   each member's last finite parameters (`sweep`);
2. `evaluate(chunk)` on the chunks `Schedule.evaluates` picks (every `eval_every` chunks but
   the last, and the last with `final_eval`); its return value lands in `chunk.evaluation`
   and its time in `Clock.eval_s` (kept out of the training time);
3. `log(chunk, clock)`: records, curves, progress;
4. `checkpoint(chunk, clock)` every `checkpoint_every` chunks and at the last;
5. `stop(chunk)`: True ends the run after this chunk (not the last), checkpointed first if
   step 4 did not just do it. `StopOnSignal` is such a hook: SIGTERM (what `timeout` and batch
   schedulers send) lets the running chunk finish and stops at its boundary, so a resumed run
   continues from there.

The caller keeps what is particular to it (a run directory, resume, the members' curves) in its
hooks; nothing of the loop runs on the device but `chunk_fn`.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np

_IMPORTED_AT = time.time()


def process_start_time() -> float:
    """Epoch seconds at which this process started (to 10 ms, from Linux's /proc: the kernel's
    start tick of the process against the uptime), so that "seconds since the command's start"
    include the interpreter's start and the imports; where /proc cannot be read, the time this
    module was imported."""
    try:
        fields = Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()
        started_after_boot = int(fields[19]) / os.sysconf("SC_CLK_TCK")  # field 22, starttime
        uptime = float(Path("/proc/uptime").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return _IMPORTED_AT
    return min(time.time() - (uptime - started_after_boot), _IMPORTED_AT)


@dataclasses.dataclass
class Clock:
    """Wall time of one segment of a run (from `start`, e.g. before the state's init)."""

    start: float = dataclasses.field(default_factory=time.time)
    compile_s: float | None = None
    """The first chunk's time (compilation included); None before it."""
    steady_s: float = 0.0
    """Time of the chunks after the first."""
    steady_chunks: int = 0
    chunk_s: float = 0.0
    """Time of every chunk."""
    chunks: int = 0
    eval_s: float = 0.0
    """Time spent in `Hooks.evaluate`."""

    def add_chunk(self, seconds: float) -> None:
        self.chunk_s += seconds
        self.chunks += 1
        if self.compile_s is None:
            self.compile_s = seconds
        else:
            self.steady_s += seconds
            self.steady_chunks += 1

    def elapsed(self) -> float:
        """Seconds since `start`."""
        return time.time() - self.start

    def train_s(self) -> float:
        """Seconds since `start` less the evaluations."""
        return self.elapsed() - self.eval_s


@dataclasses.dataclass
class Chunk:
    """One chunk as the hooks see it."""

    index: int
    """0-based over the whole run (a resumed run starts past 0)."""
    state: Any
    """The state after the chunk (on the device)."""
    metrics: dict
    """The chunk's metrics on the host, each [iterations] (or [members, iterations])."""
    seconds: float
    """Wall time of the chunk call and the metrics' transfer."""
    last: bool
    """Whether this is the run's last chunk."""
    wall_s: float
    """`Clock.elapsed()` at the end of the chunk, before its evaluation."""
    train_s: float
    """`Clock.train_s()` at the end of the chunk, before its evaluation."""
    evaluation: Any = None
    """What `Hooks.evaluate` returned for this chunk (None if it did not run)."""


@dataclasses.dataclass(frozen=True)
class Schedule:
    """Which chunks the loop runs, evaluates and checkpoints."""

    num_chunks: int
    first_chunk: int = 0
    """Where a resumed run starts."""
    eval_every: int = 0
    """Evaluate every this many chunks (not at the last; 0: never periodically)."""
    final_eval: bool = False
    """Evaluate at the last chunk too."""
    checkpoint_every: int = 0
    """Checkpoint every this many chunks and at the last (0: never)."""

    def evaluates(self, index: int) -> bool:
        last = index + 1 == self.num_chunks
        if last:
            return self.final_eval
        return bool(self.eval_every) and (index + 1) % self.eval_every == 0

    def checkpoints(self, index: int) -> bool:
        return bool(self.checkpoint_every) and ((index + 1) % self.checkpoint_every == 0
                                                or index + 1 == self.num_chunks)


@dataclasses.dataclass(frozen=True)
class Hooks:
    """What a run does between chunks (each optional; see the module docstring)."""

    check: Callable[[Chunk], None] | None = None
    evaluate: Callable[[Chunk], Any] | None = None
    log: Callable[[Chunk, Clock], None] | None = None
    checkpoint: Callable[[Chunk, Clock], None] | None = None
    stop: Callable[[Chunk], bool] | None = None


class StopOnSignal:
    """A `Hooks.stop` that is True once SIGTERM arrived, while entered as a context manager.

    The handler only notes the signal, so the chunk, evaluation or file write under way
    finishes; a second SIGTERM meets the handler from before (by default: the process ends at
    once). Outside the main thread, where Python cannot set handlers, it never stops."""

    def __init__(self, signals: tuple[int, ...] = (signal.SIGTERM,)):
        self.signals = signals
        self.received: int | None = None
        """The signal that arrived (None before)."""
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> "StopOnSignal":
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._note) for s in self.signals}
        return self

    def __exit__(self, *exc) -> None:
        for s in self._previous:
            self._restore(s)
        self._previous = {}

    def _restore(self, signum: int) -> None:
        previous = self._previous[signum]
        # None: a handler set outside Python, which cannot be put back; the default is closest.
        signal.signal(signum, signal.SIG_DFL if previous is None else previous)

    def _note(self, signum: int, frame) -> None:
        self.received = signum
        self._restore(signum)

    def __call__(self, chunk: Chunk) -> bool:
        return self.received is not None


def run_chunks(chunk_fn: Callable, state, schedule: Schedule, hooks: Hooks,
               clock: Clock | None = None) -> tuple[Any, Clock]:
    """Run chunks `first_chunk .. num_chunks - 1` with the hooks (fewer when `Hooks.stop` ends
    the run); returns (the state after the last chunk run, clock)."""
    clock = clock or Clock()
    for index in range(schedule.first_chunk, schedule.num_chunks):
        t0 = time.time()
        state, metrics = chunk_fn(state)
        metrics = jax.device_get(metrics)
        seconds = time.time() - t0
        clock.add_chunk(seconds)
        chunk = Chunk(index=index, state=state, metrics=metrics, seconds=seconds,
                      last=index + 1 == schedule.num_chunks, wall_s=clock.elapsed(),
                      train_s=clock.train_s())
        if hooks.check is not None:
            hooks.check(chunk)
        if hooks.evaluate is not None and schedule.evaluates(index):
            t_eval = time.time()
            chunk.evaluation = hooks.evaluate(chunk)
            clock.eval_s += time.time() - t_eval
        if hooks.log is not None:
            hooks.log(chunk, clock)
        checkpointed = hooks.checkpoint is not None and schedule.checkpoints(index)
        if checkpointed:
            hooks.checkpoint(chunk, clock)
        if hooks.stop is not None and not chunk.last and hooks.stop(chunk):
            if hooks.checkpoint is not None and not checkpointed:
                hooks.checkpoint(chunk, clock)
            break
    return state, clock


def chunk_means(metrics: dict, axis: int = -1) -> dict:
    """Each metric of a chunk, its iterations along `axis`, reduced to one value per chunk.

    `episode/*` figures are means over the episodes that ended in the chunk: each iteration's
    mean (over the episodes that ended in it) weighted by its `episode/count`, so an iteration in
    which no episode ended counts for nothing (a plain mean over iterations would count it as an
    episode of 0 % success, 0 % collisions and 0 % timeouts). `episode/count` is the total over
    the chunk; with no episode ended the `episode/*` figures are 0. Every other metric is the mean
    over the iterations. NumPy arrays in, NumPy arrays (or scalars) out."""
    counts = np.asarray(metrics["episode/count"], np.float64) if "episode/count" in metrics else None
    out = {}
    for name, value in metrics.items():
        v = np.asarray(value, np.float64)
        if name == "episode/count":
            out[name] = v.sum(axis=axis)
        elif name.startswith("episode/") and counts is not None:
            total = counts.sum(axis=axis)
            out[name] = (v * counts).sum(axis=axis) / np.maximum(total, 1.0)
        else:
            out[name] = v.mean(axis=axis)
    return out
