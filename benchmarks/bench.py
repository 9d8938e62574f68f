"""Throughput of mjxnav on whatever device JAX finds (`python -m benchmarks.bench`, from the
repository root).

Eight sections, each a function returning a JSON-ready dict, all in one process and one run so
that their ratios compare like with like (benchmarks/README.md explains every number):

- `env_section` (here): `NavEnv.step` (physics 20 substeps, controller, LiDAR, reward,
  auto-reset), vmapped over num_envs and run as a jitted `lax.scan` of `scan_steps` steps, for
  each backend and num_envs of the sweep; env steps/s, ms per batched step, device memory per
  environment.
- `stages.stages_section`: each stage of the step alone at one num_envs (physics, controller,
  control period, LiDAR, layout sampling, reset, reward and collision, the step without the
  vehicle, the full step), with the same harness, on the library's own stage functions.
- `training.ppo_section`: `ppo.make_train(config, NavEnv(config.env))` end to end on presets:
  the first `train_chunk` call (compile + run) and steady-state steps/s over the following
  chunks.
- `training.members_section`: N sweep members of E envs each in one `jax.vmap(Trainer.chunk)`
  (`mjxnav.sweep`'s program) against one run of N * E envs: what a sweep costs.
- `training.encoders_section`: the same PPO with the conv, min-pool and convpool LiDAR encoders
  against the MLP.
- `training.brax_section`: `brax.training.agents.ppo.train` on the same NavEnv at matched
  settings, timed from its progress callbacks, beside mjxnav's figure for the same preset.
- `scaling.scaling_section`: the LiDAR scan and the full env step as obstacle slots and beams
  grow.
- `dynamic.dynamic_section`: env steps/s of the `dynamic` level (12 moving cylinders) beside
  the static `random` level, at each num_envs of the sweep (issue 39's cost target).

The measuring harness is `benchmarks.harness`, the result document `benchmarks.report`, and
what brax 0.14.2 needs on a newer jax `benchmarks.brax_compat`. The JSON (and a markdown table
beside it) is rewritten atomically after every measured point, so a run cut off by a time limit
keeps what it measured; `status` says "complete" at the end. `--budget-s` shares the run's time
among the sections and skips the points left when one runs late.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
import shlex
import sys
import traceback
from pathlib import Path

import jax

from benchmarks.dynamic import dynamic_section
from benchmarks.harness import (DEFAULT_SECTIONS, SECTIONS, Clock, Settings, default_settings,
                                env_config, fmt_rate, guarded, log, make_env, measure_env_step,
                                skipped)
from benchmarks.mjx_variants import VARIANTS, mjx_variants_section
from benchmarks.report import Report, points_with_status
from benchmarks.scaling import scaling_section
from benchmarks.stages import stages_section
from benchmarks.time_to_success import time_to_success_section
from benchmarks.training import brax_section, encoders_section, members_section, ppo_section
from mjxnav.learn import checkpoint
from mjxnav.config import to_dict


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
                point = skipped(stopped[backend])
            elif clock.late():
                point = skipped("time budget")
            else:
                point = guarded(clock, label, measure_env_step, envs[backend], n, settings,
                                 jax.random.fold_in(key, n))
                if point["status"] == "oom":
                    stopped[backend] = f"out of memory at num_envs={n}"
            point = {"backend": backend, "num_envs": n, **point}
            out["points"].append(point)
            if point["status"] == "ok":
                peak = point["peak_bytes_per_env"]
                log(clock, f"{label}: {fmt_rate(point['env_steps_per_s'])} steps/s, "
                           f"{point['ms_per_step']:.3f} ms/step, compile {point['compile_s']:.1f} s"
                           + (f", peak {peak / 1024:.1f} KiB/env" if peak else ""))
            report.save(clock)
    return out


# ------------------------------------------------------------------------------------- CLI

SECTION_FUNCTIONS = {"env": env_section, "stages": stages_section,
                     "mjx_variants": mjx_variants_section, "ppo": ppo_section,
                     "members": members_section, "encoders": encoders_section,
                     "brax": brax_section, "scaling": scaling_section,
                     "time_to_success": time_to_success_section,
                     "dynamic": dynamic_section}


def _int_list(text: str) -> tuple[int, ...]:
    return tuple(int(x) for x in text.split(",") if x.strip())


def _splits(text: str) -> tuple[tuple[int, int], ...]:
    """"4x4096,8x2048" -> ((4, 4096), (8, 2048))."""
    try:
        pairs = tuple(tuple(int(v) for v in x.lower().split("x")) for x in text.split(",") if x.strip())
    except ValueError:
        pairs = ()
    if not pairs or any(len(p) != 2 or min(p) < 1 for p in pairs):
        raise argparse.ArgumentTypeError(f"give NxE pairs of whole numbers >= 1, e.g. 4x4096,8x2048 (got {text!r})")
    return pairs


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

    p = argparse.ArgumentParser(prog="python -m benchmarks.bench",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="benchmarks/results", help="folder of the JSON and markdown")
    p.add_argument("--sections", type=_name_list(SECTIONS), default=DEFAULT_SECTIONS,
                   help=f"comma-separated subset of {','.join(SECTIONS)} (default "
                        f"{','.join(DEFAULT_SECTIONS)})")
    p.add_argument("--num-envs", type=_int_list, default=None, help="env sweep, e.g. 4096,16384")
    p.add_argument("--stage-num-envs", type=int, default=None, help="num_envs of the stages")
    p.add_argument("--scaling-num-envs", type=int, default=None, help="num_envs of the scaling")
    p.add_argument("--backends", type=_name_list(("mjx", "rigid")), default=None,
                   help="physics backends to measure (default mjx,rigid)")
    p.add_argument("--presets", type=_name_list(tuple(PRESETS)), default=None,
                   help="training presets of the ppo and brax sections (default gpu,paper)")
    p.add_argument("--member-splits", type=_splits, default=None,
                   help="N members x E envs of the members section, e.g. 4x4096,8x2048")
    p.add_argument("--repeats", type=int, default=None, help="timed repeats per measurement")
    p.add_argument("--scan-steps", type=int, default=None, help="env steps per jitted call")
    p.add_argument("--budget-s", type=float, default=None,
                   help="wall-time budget of the run (default 540 on an accelerator)")
    p.add_argument("--quick", action="store_true", help="tiny sizes (tests, CPU smoke runs)")
    p.add_argument("--tag", default=None, help="short name in the file names (default full/quick)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mjx-variants", type=_name_list(tuple(VARIANTS)), default=None,
                   help="variants of the mjx_variants section, e.g. unroll4,trim_unroll4 (default all)")
    p.add_argument("--preset", choices=tuple(PRESETS), default=None,
                   help="training preset of the time_to_success section (default gpu)")
    p.add_argument("--seeds", type=_int_list, default=None,
                   help="seeds of the time_to_success section (default 0,1,2)")
    p.add_argument("--train-args", default=None,
                   help="more mjxnav.train options of time_to_success, one string, e.g. "
                        "'--ppo.total-timesteps 100000000 --eval-every-chunks 5'")
    p.add_argument("--tts-cache", choices=("warm", "cold", "user"), default=None,
                   help="compile cache of time_to_success: one fresh folder for all seeds "
                        "(warm, the default), one per seed (cold), or the user's")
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
        "budget_s": args.budget_s, "member_splits": args.member_splits,
        "tts_preset": args.preset, "tts_seeds": args.seeds, "tts_cache": args.tts_cache,
        "tts_args": None if args.train_args is None else tuple(shlex.split(args.train_args)),
        "mjx_variants": args.mjx_variants,
    }
    return dataclasses.replace(s, **{k: v for k, v in over.items() if v is not None})


def run(settings: Settings, sections: tuple[str, ...], out_dir: str | Path, tag: str,
        argv: list[str], seed: int = 0) -> Report:
    """Measure `sections` in order, saving after every point; returns the finished Report."""
    sections = tuple(s for s in SECTIONS if s in sections)
    clock = Clock(settings.budget_s, sections)
    report = Report(out_dir, tag, settings, argv)
    log(clock, f"benchmarks.bench on {report.data['machine']['device_kind']} "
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


if __name__ == "__main__":
    sys.exit(main())
