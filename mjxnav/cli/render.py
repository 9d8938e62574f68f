"""`python -m mjxnav.render`: a video or still of one flight of a policy.

    python -m mjxnav.render --policy runs/gpu-random --scenario env1 --out rollout.mp4
    python -m mjxnav.render --policy runs/cpu-6x6 --scenario 6x6 --out flight.gif --trial 3
    python -m mjxnav.render --policy runs/cpu-6x6 --scenario env2 --out flight.png

The flight is trial `--trial` of the evaluation stream of `mjxnav.evaluate` (same layouts for the
same `--seed`), flown with the policy mean (or samples with `--stochastic`) until the episode
ends, or `--hover-s` seconds after the goal is first reached.

Two renderers:
- `mujoco`: MuJoCo's offscreen renderer, headless through EGL (`MUJOCO_GL=egl`, the default
  here), on the arena's MJCF (`arena.to_mjcf`): the `top` camera beside the vehicle's `chase`
  camera, with the LiDAR beams (red: a return within range, pale: none) and the path drawn.
- `matplotlib`: a top-down animation of the same flight (arena, path, beams, vehicle), which
  needs no GL. `--renderer auto` (the default) tries MuJoCo in a subprocess first and falls
  back to matplotlib with a one-line message when no GL context can be made; an explicit
  `--renderer mujoco` never falls back: it fails with the reason.

Outputs by suffix: `.png` the last frame (the whole path, the last scan); `.gif` an animation
through Pillow; `.mp4` H.264 through an ffmpeg executable (`ffmpeg` on PATH or the one bundled
with the `imageio-ffmpeg` package); without one, a `.gif` is written beside it instead, and
the command says so.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

from mjxnav import evaluation, resources
from mjxnav import scenarios as registry
from mjxnav.errors import check_count, check_seed
from mjxnav.io_safe import UnsafeOutput, check_output
from mjxnav.learn.checkpoint import CheckpointError, load_policy, probe_writable
from mjxnav.viz import render as render_lib
from mjxnav.viz.render import RENDERERS, SUFFIXES

# ------------------------------------------------------------------------------------ CLI


def _parse(argv):

    p = argparse.ArgumentParser(prog="python -m mjxnav.render", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--policy", required=True, help="run directory, policy.json/policy.npz or checkpoint")
    p.add_argument("--scenario", default="env1", help=f"one of {', '.join(registry.names())} (default env1)")
    p.add_argument("--out", default="rollout.mp4", help="output file: .mp4, .gif or .png")
    p.add_argument("--trial", type=int, default=0, help="which layout of the evaluation stream")
    p.add_argument("--seed", type=int, default=0, help="seed of the evaluation layouts (as evaluate)")
    p.add_argument("--stochastic", action="store_true", help="sample actions instead of the mean")
    p.add_argument("--renderer", default="auto", choices=RENDERERS)
    p.add_argument("--fps", type=float, default=20.0, help="frames per second of flight time")
    p.add_argument("--hover-s", type=float, default=1.0,
                   help="stop this long after the first goal reach; < 0 renders the whole episode")
    p.add_argument("--width", type=int, default=480, help="pixels per camera view")
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--cameras", default="top,chase", help="MuJoCo cameras side by side")
    args = p.parse_args(argv)
    if not registry.is_registered(args.scenario):
        raise ValueError(f"--scenario must be one of {', '.join(registry.names())} (got {args.scenario!r})")
    if Path(args.out).suffix not in SUFFIXES:
        raise ValueError(f"--out must end in {', '.join(SUFFIXES)} (got {args.out!r})")
    if args.trial < 0 or args.fps <= 0 or args.width < 16 or args.height < 16:
        raise ValueError("--trial must be >= 0, --fps > 0, --width and --height >= 16")
    check_seed(args.seed)
    check_count(args.trial, "--trial", low=0)
    for name in ("fps", "hover_s"):
        if not math.isfinite(getattr(args, name)):
            raise ValueError(f"--{name.replace('_', '-')} must be a finite number (got {getattr(args, name)})")
    return args


def _check_writable(out: Path) -> None:
    """Create the output's folder and write a probe file in it, before the flight is flown."""

    try:
        check_output(out)
        probe_writable(out.parent)
    except UnsafeOutput as e:
        raise ValueError(f"--out {e}") from None
    except OSError as e:
        raise ValueError(f"--out {out}: its folder is not writable ({e.strerror or e})") from None


def main(argv=None) -> int:
    try:
        args = _parse(argv)
        _check_writable(Path(args.out))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    renderer = args.renderer
    if renderer in ("auto", "mujoco"):
        ok, reason = render_lib.gl_available()
        if ok:
            # MuJoCo picks its GL backend when first imported: set it before anything imports it.
            os.environ.setdefault("MUJOCO_GL", "egl")
        elif renderer == "mujoco":
            print(f"error: --renderer mujoco: {reason} (--renderer matplotlib draws without GL)",
                  file=sys.stderr)
            return 2
        else:
            print(f"{reason}; using the matplotlib top-down view", file=sys.stderr)
            renderer = "matplotlib"

    try:
        policy = load_policy(args.policy)
        # The flight draws the layouts 0..trial of the evaluation stream (as evaluate does).
        resources.check_fits(evaluation.layouts_bytes(args.scenario, args.trial + 1,
                                                      policy.env_config.arena), f"--trial {args.trial}")
    except (CheckpointError, resources.TooLarge) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if policy.note:
        print(policy.note, file=sys.stderr)
    flight = render_lib.record_flight(policy, args.scenario, args.trial, args.seed, not args.stochastic)
    cameras = tuple(c.strip() for c in args.cameras.split(",") if c.strip())
    try:
        path, used, notes = render_lib.render(flight, policy.env_config, args.out, renderer, args.fps,
                                   None if args.hover_s < 0 else args.hover_s, args.width,
                                   args.height, cameras)
    except (OSError, RuntimeError) as e:
        print(f"error: cannot write {args.out}: {e.strerror if isinstance(e, OSError) and e.strerror else e}",
              file=sys.stderr)
        return 2
    if notes:
        print(notes, file=sys.stderr)
    print(f"wrote {path} ({used}, {args.scenario} trial {args.trial}: {flight.outcome}, "
          f"{(len(flight.position) - 1) * flight.control_period_s:.2f} s flown)")
    return 0
