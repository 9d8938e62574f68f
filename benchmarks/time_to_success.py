"""The time_to_success section: how long a user waits for a policy that works (issue 40).

Each seed of `Settings.tts_seeds` runs `python -m mjxnav.train --preset P --seed S` (plus
`Settings.tts_args`) in a fresh process, one after the other, and the section reads its
metrics.jsonl: every held-out evaluation (periodic and final) with `eval/since_start_s`, the
seconds from the process's start (imports and compilation included) to the evaluation's end.
Time to X % is the first evaluation at or above X % (`THRESHOLDS`); None when none reached it.
Per seed and the median over seeds, the curve (success against seconds) as JSON, a PNG beside
the report and a markdown table.

The compile cache (`Settings.tts_cache`): "warm" gives the seeds one fresh folder, so the
first seed compiles and the others load (the case of a user's second run); "cold" a fresh folder
per seed (every seed compiles); "user" the command's own default (`mjxnav.cli.compile_cache`).
"""

from __future__ import annotations

import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from benchmarks.harness import Clock, Settings, log
from benchmarks.report import Report, _md_table

THRESHOLDS = (0.90, 0.95)


def evaluations(metrics_path: Path) -> list[dict]:
    """Every evaluation of a run's metrics.jsonl: env_steps, since_start_s, success, collision
    and whether it is the final one, in the order written."""
    out = []
    for line in metrics_path.read_text().splitlines():
        r = json.loads(line)
        if "eval/success_rate" in r and "eval/since_start_s" in r:
            out.append({"env_steps": r["env_steps"], "since_start_s": r["eval/since_start_s"],
                        "success": r["eval/success_rate"],
                        "collision": r.get("eval/collision_rate"),
                        "final": bool(r.get("final_eval"))})
    return out


def time_to(curve: list[dict], threshold: float) -> dict | None:
    """The first evaluation of `curve` at or above `threshold` ({since_start_s, env_steps}), or
    None."""
    for point in curve:
        if point["success"] >= threshold - 1e-12:
            return {"since_start_s": point["since_start_s"], "env_steps": point["env_steps"]}
    return None


def _train(seed: int, settings: Settings, run_dir: Path, cache: str | None, timeout_s: float):
    command = [sys.executable, "-m", "mjxnav.train", "--preset", settings.tts_preset, "--seed",
               str(seed), "--run-dir", str(run_dir), "--no-progress", *settings.tts_args]
    if cache is not None:
        command += ["--compile-cache", cache]
    env = dict(os.environ)
    if cache is not None:
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
    t0 = time.time()
    proc = subprocess.run(command, capture_output=True, text=True, timeout=timeout_s, env=env,
                          check=False)
    return command, proc, time.time() - t0


def time_to_success_section(settings: Settings, clock: Clock, report: Report,
                            key: jax.Array) -> dict:
    """Train each seed in a subprocess and report its times to THRESHOLDS (module docstring)."""
    out = {"what": "python -m mjxnav.train per seed in a fresh process; seconds from the "
                   "process's start (compilation included) to the first held-out evaluation "
                   "at or above each threshold",
           "preset": settings.tts_preset, "args": list(settings.tts_args),
           "cache": settings.tts_cache, "seeds": {}}
    report.data["sections"]["time_to_success"] = out
    work = Path(tempfile.mkdtemp(prefix="mjxnav-tts-"))
    try:
        for seed in settings.tts_seeds:
            if clock.late():
                out["seeds"][str(seed)] = {"status": "skipped", "reason": "time budget"}
                continue
            cache = {"warm": str(work / "xla"), "cold": str(work / f"xla-{seed}"),
                     "user": None}[settings.tts_cache]
            run_dir = work / f"seed-{seed}"  # checkpoints and all: removed at the end
            remaining = max(60.0, settings.budget_s - clock.elapsed())
            try:
                command, proc, wall = _train(seed, settings, run_dir, cache, remaining)
            except subprocess.TimeoutExpired:
                # The evaluations it made before the budget ran out still tell the times.
                record = {"status": "error", "error": "timed out", "wall_s": remaining}
                if (run_dir / "metrics.jsonl").exists():
                    curve = evaluations(run_dir / "metrics.jsonl")
                    record.update(curve=curve, **{f"time_to_{round(100 * t)}": time_to(curve, t)
                                                  for t in THRESHOLDS})
                out["seeds"][str(seed)] = record
                continue
            record = {"command": command[1:], "wall_s": wall, "returncode": proc.returncode}
            if proc.returncode != 0:
                record.update(status="error", error=proc.stderr[-2000:])
            else:
                curve = evaluations(run_dir / "metrics.jsonl")
                summary = json.loads((run_dir / "summary.json").read_text())
                record.update(status="ok", curve=curve, compile_s=summary.get("compile_s"),
                              steps_per_s=summary.get("steps_per_s"),
                              env_steps=summary.get("env_steps"),
                              final_success=summary["eval"]["success_rate"],
                              final_collision=summary["eval"]["collision_rate"],
                              config=json.loads((run_dir / "config.json").read_text())["config"],
                              **{f"time_to_{round(100 * t)}": time_to(curve, t) for t in THRESHOLDS})
                reached = ", ".join(
                    f"{round(100 * t)} % at " + (f"{r['since_start_s']:.0f} s" if r else "never")
                    for t in THRESHOLDS for r in [record[f"time_to_{round(100 * t)}"]])
                log(clock, f"time_to_success seed {seed}: {reached}; final "
                           f"{100 * record['final_success']:.1f} % after {wall:.0f} s")
            out["seeds"][str(seed)] = record
            _summarize(out)
            report.save(clock)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    _summarize(out)
    png = report.json_path.with_name(report.json_path.stem + "_time_to_success.png")
    if any(r.get("curve") for r in out["seeds"].values()):
        plot(out, png)
        out["png"] = png.name
    out["markdown"] = markdown(out)
    return out


def _summarize(out: dict) -> None:
    """Median over the seeds that ran of each time (a seed that never reached it counts as
    infinitely slow: the median is None when half or more did not)."""
    ok = [r for r in out["seeds"].values() if r.get("status") == "ok"]
    for t in THRESHOLDS:
        name = f"time_to_{round(100 * t)}"
        times = [r[name]["since_start_s"] if r[name] else float("inf") for r in ok]
        median = statistics.median(times) if times else None
        out[f"median_{name}_s"] = median if median is not None and median < float("inf") else None
    out["markdown"] = markdown(out)


def plot(out: dict, path: Path) -> None:
    fig = Figure(figsize=(6.4, 4.0))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for seed, r in out["seeds"].items():
        if r.get("curve"):
            ax.plot([p["since_start_s"] for p in r["curve"]],
                    [100 * p["success"] for p in r["curve"]], marker="o", ms=3,
                    label=f"seed {seed}")
    for t in THRESHOLDS:
        ax.axhline(100 * t, color="grey", lw=0.8, ls="--")
    ax.set_xlabel("seconds since the command's start (compilation included)")
    ax.set_ylabel("held-out success, %")
    ax.set_ylim(0, 100)
    ax.set_title(f"time to success: preset {out['preset']} {' '.join(out['args'])}", fontsize=8)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def markdown(out: dict) -> str:
    def t(r):
        return "never" if r is None else f"{r['since_start_s']:.1f} s ({r['env_steps'] / 1e6:.1f} M steps)"

    rows = []
    for seed, r in out["seeds"].items():
        if r.get("status") != "ok":
            rows.append([seed, r.get("status", "-"), "-", "-", "-", "-", "-"])
            continue
        rows.append([seed, t(r["time_to_90"]), t(r["time_to_95"]),
                     f"{100 * r['final_success']:.1f} % / {100 * r['final_collision']:.1f} %",
                     f"{r['wall_s']:.1f} s", f"{r['compile_s']:.1f} s",
                     "-" if r.get("steps_per_s") is None else f"{r['steps_per_s'] / 1e6:.2f} M"])
    med = {k: out.get(f"median_time_to_{k}_s") for k in (90, 95)}
    rows.append(["median", *("-" if med[k] is None else f"{med[k]:.1f} s" for k in (90, 95)),
                 "", "", "", ""])
    return "\n".join([
        f"## Time to success (preset {out['preset']} {' '.join(out['args'])}; cache {out['cache']})",
        "", out["what"] + ".", "",
        _md_table(["seed", "to >= 90 %", "to >= 95 %", "final success / collision",
                   "command wall", "first chunk", "steps/s"], rows)]
        + (["", f"![curves]({out['png']})"] if out.get("png") else []))
