"""`python -m mjxnav.arena`: one scenario's layout, written as MJCF and drawn with the LiDAR scan
from its start.

    python -m mjxnav.arena --scenario random --seed 4 --out arena.xml --png arena.png

The generators, the Layout and the MJCF export are `mjxnav.sim.arena`'s (its docstring lists
every scenario); bad input prints one line and exits with status 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import numpy as np

from mjxnav import scenarios
from mjxnav.config import ArenaConfig, ConfigError
from mjxnav.errors import UsageError, check_seed
from mjxnav.io_safe import atomic_output, atomic_write, check_output
from mjxnav.sim import lidar
from mjxnav.sim.arena import scenario, to_mjcf
from mjxnav.viz import plots

# -------------------------------------------------------------------------------------- CLI


def main(argv: list[str] | None = None) -> int:
    """`python -m mjxnav.arena --scenario NAME [--seed S] --out FILE.xml [--png FILE.png]`."""

    parser = argparse.ArgumentParser(prog="python -m mjxnav.arena",
                                     description="Write a scenario's MJCF and draw it from above.")
    parser.add_argument("--scenario", required=True, help=", ".join(scenarios.names()))
    parser.add_argument("--seed", type=int, default=None,
                        help="seed of the random draws (default: the canonical layout)")
    parser.add_argument("--out", default=None, help="MJCF file to write")
    parser.add_argument("--png", default=None, help="top-down drawing to write")
    parser.add_argument("--flight-height-m", type=float, default=1.0)
    args = parser.parse_args(argv)
    try:
        if args.out is None and args.png is None:
            raise ConfigError("give --out FILE.xml and/or --png FILE.png")
        wall_h = ArenaConfig().wall_height_m
        if not (0 < args.flight_height_m < wall_h):  # NaN fails too
            raise ConfigError(f"--flight-height-m must be in (0, {wall_h:g}) m, below the walls' "
                              f"height (got {args.flight_height_m})")
        if args.png is not None and Path(args.png).suffix.lower() != ".png":
            raise ConfigError(f"--png must name a .png file (got {args.png!r})")
        if args.seed is not None:
            check_seed(args.seed)
        for out in (args.out, args.png):
            if out is not None:
                check_output(out)
        key = None if args.seed is None else jax.random.PRNGKey(args.seed)
        layout = scenario(args.scenario, key)
        if args.out:
            xml = to_mjcf(layout, flight_height_m=args.flight_height_m)
            atomic_write(args.out, xml.encode())
            print(f"wrote {args.out}")
        if args.png:
            scan = lidar.scan(layout, layout.start, layout.start_yaw)
            fig = plots.layout_figure(layout, title=f"{args.scenario} (seed {args.seed})",
                                      ranges_m=np.asarray(scan))
            with atomic_output(args.png) as tmp:
                fig.savefig(tmp, dpi=120, bbox_inches="tight", format="png")
            print(f"wrote {args.png}")
    except (ConfigError, UsageError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0
