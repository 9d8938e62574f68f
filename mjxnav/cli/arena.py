"""Procedural walled arenas: scenario generators and MJCF export of `mjxnav.sim.layout.Layout`.

A `Layout` (defined in `mjxnav.sim.layout` with its distance queries, and re-exported here) has a
fixed shape (`ArenaConfig.max_walls` wall boxes, `max_cylinders` cylinders), so every arena
fits one compiled model. Unused slots are marked invalid and parked far below
the floor, outside every sensor's reach. The LiDAR (`mjxnav.sim.lidar`), the collision check
(`distance_to_obstacles`) and the batched MJX model (`write_geoms`) all read the same Layout
arrays: one source of truth for the geometry.

Coordinates: x forward (start side at -x, goal side at +x), y left, z up, metres. Walls are
boxes that stand on the floor and are `wall_height_m` tall; cylinders likewise.

Scenarios (`scenario(name, key)`; the names live in the registry `mjxnav.scenarios`, where
`register_scenario` adds new generators):
- `6x6`, `9x9`, `12x12`: square enclosures of that inner side centered at the origin, with the
  paper's interior wall at x = 1.0 and its opening at y = 0.5..2.0 (Figure 7);
- `open`: the same interior wall, `open_span_m` long, with no enclosure; the flight region is a
  square of side `open_bounds_m`;
- `random`: Figure 10's randomized environment: enclosure sides, interior-wall position, gap
  position and width, start, goal and 0..`random_num_cylinders` cylinders all drawn per key;
  `random-dense` draws the same with `random_num_cylinders`..`max_cylinders` cylinders (for
  training mixes such as "random:1,random-dense:1": more cylinders in the way);
- `env1`..`env4`: Table 3's test layouts exactly as printed. The paper flew them indoors and
  does not give the room, so we assume a 6 m x 6 m enclosure around them.

With a key, the fixed arenas (6x6, 9x9, 12x12, open) draw start and goal at random on the two
sides of the interior wall; with `key=None` they use canonical positions (the middle of each
side, y = 0). `random` has no canonical layout: `key=None` gives the draw of `PRNGKey(0)`.
Table 3 layouts always use the table's positions.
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
