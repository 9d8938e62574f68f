"""Matplotlib figures of arenas, flights and evaluation results (compare the paper's Figs. 7-14).

Every function takes numpy-convertible data (a `Layout`, an `evaluate.Rollout`, plain arrays)
and returns a `matplotlib.figure.Figure` built without pyplot, on the Agg canvas: nothing is
registered in pyplot's global figure list, so nothing leaks between calls, and a script, a test
or a notebook (which displays a returned Figure) can use them alike. `save(fig, path)` writes a
PNG and releases the figure.

Conventions: x forward (start side at -x, goal side at +x), y left, metres; the arena is drawn
from above with equal axes. Outcome colors: success green, collision red, timeout orange.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import jax
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Polygon, Rectangle

from mjxnav.config import EnvConfig, LidarConfig
from mjxnav.io_safe import atomic_output

OUTCOME_COLORS = {"success": "tab:green", "collision": "tab:red", "timeout": "tab:orange"}
"""Line color of a trial by its outcome."""

WALL_COLOR = "#8c7360"
CYLINDER_COLOR = "#3f73b3"
GOAL_COLOR = "tab:green"
START_COLOR = "black"
BEAM_HIT_COLOR = "tab:red"
BEAM_MISS_COLOR = "#b8c4d6"


def new_figure(width_in: float = 6.0, height_in: float = 5.0, dpi: int = 100) -> Figure:
    """A Figure on its own Agg canvas, outside pyplot's state."""
    fig = Figure(figsize=(width_in, height_in), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save(fig: Figure, path: str | Path, dpi: int | None = None) -> Path:
    """Write the figure as a PNG (folders created; atomically, `mjxnav.io_safe.atomic_output`)
    and clear it; returns the path."""
    path = Path(path)
    with atomic_output(path) as tmp:
        fig.savefig(tmp, dpi=dpi or fig.dpi, format=path.suffix.lstrip(".") or "png")
    fig.clear()
    return path


def to_rgb(fig: Figure) -> np.ndarray:
    """The figure rendered to an (H, W, 3) uint8 image (for animations)."""
    canvas = fig.canvas if isinstance(fig.canvas, FigureCanvasAgg) else FigureCanvasAgg(fig)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


# ------------------------------------------------------------------------------- the arena


def _np_tree(tree):

    return jax.tree_util.tree_map(np.asarray, tree)


def layout_at(layouts, index: int):
    """Layout `index` of a batched Layout (every leaf with a leading trial axis), as numpy."""

    return jax.tree_util.tree_map(lambda a: np.asarray(a)[index], layouts)


def _box_corners(center, half, yaw) -> np.ndarray:
    """(4, 2) corners of a 2-D box, counter-clockwise."""
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half
    rot = np.array([[c, -s], [s, c]])
    return local @ rot.T + center


def draw_layout(ax, layout, goal_radius_m: float = 1.0, *, show_start: bool = True,
                show_goal: bool = True, show_gap: bool = True, show_bounds: bool = True,
                margin_m: float = 0.5, alpha: float = 1.0) -> None:
    """Draw one Layout from above on `ax`: walls, cylinders, the flight region, the gap, the
    start (a black triangle pointing along the start heading) and the goal region.

    Args:
      ax: a matplotlib Axes; its limits are set to the flight region plus `margin_m`.
      layout: one `mjxnav.arena.Layout` (unbatched; see `layout_at`).
      goal_radius_m: radius of the goal region drawn around `layout.goal`.
    """
    lay = _np_tree(layout)
    if lay.wall_valid.ndim != 1:
        raise ValueError("draw_layout takes one layout, not a batch: use layout_at(layouts, i)")
    (x0, y0), (x1, y1) = lay.bounds
    if show_bounds:
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ls="--", lw=0.8,
                               ec="0.55", alpha=alpha, zorder=1))
    for valid, center, half, yaw in zip(lay.wall_valid, lay.wall_center, lay.wall_half, lay.wall_yaw):
        if valid:
            ax.add_patch(Polygon(_box_corners(center, half, yaw), closed=True, fc=WALL_COLOR,
                                 ec="none", alpha=alpha, zorder=2))
    for valid, center, radius in zip(lay.cyl_valid, lay.cyl_center, lay.cyl_radius):
        if valid:
            ax.add_patch(Circle(center, radius, fc=CYLINDER_COLOR, ec="none", alpha=alpha, zorder=2))
    if show_gap and bool(lay.has_gap):
        wall_x, lo, hi = lay.gap
        ax.plot([wall_x, wall_x], [lo, hi], color=WALL_COLOR, ls=":", lw=1.2, alpha=alpha, zorder=2)
    if show_goal:
        ax.add_patch(Circle(lay.goal, goal_radius_m, fc=GOAL_COLOR, ec=GOAL_COLOR, alpha=0.18 * alpha,
                            lw=1.0, zorder=1))
        ax.plot(*lay.goal, marker="*", color=GOAL_COLOR, ms=10, alpha=alpha, zorder=4)
    if show_start:
        ax.plot(*lay.start, marker=(3, 0, np.degrees(float(lay.start_yaw)) - 90), color=START_COLOR,
                ms=9, ls="none", alpha=alpha, zorder=4)
    ax.set_xlim(x0 - margin_m, x1 + margin_m)
    ax.set_ylim(y0 - margin_m, y1 + margin_m)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def beam_angles_rad(num_beams: int, fov_deg: float = 270.0) -> np.ndarray:
    """(B,) beam directions relative to the heading, rad (`LidarConfig.beam_angles`, float64)."""

    return LidarConfig(num_beams=num_beams, fov_deg=fov_deg).beam_angles()


def beam_endpoints(position_xy, yaw_rad: float, ranges_m, fov_deg: float = 270.0) -> np.ndarray:
    """(B, 2) world endpoints of a scan's beams (beam i at yaw - fov/2 + i fov / (B - 1))."""
    ranges_m = np.asarray(ranges_m, np.float64)
    angles = yaw_rad + beam_angles_rad(ranges_m.shape[-1], fov_deg)
    return np.asarray(position_xy)[:2] + ranges_m[:, None] * np.stack([np.cos(angles), np.sin(angles)], -1)


def draw_scan(ax, position_xy, yaw_rad: float, ranges_m, range_m: float = 5.0,
              fov_deg: float = 270.0, every: int = 4, lw: float = 0.5) -> None:
    """Draw every `every`-th beam of one scan: red up to a return, pale blue where nothing is
    within `range_m`, and the returns themselves as dots."""
    ranges_m = np.asarray(ranges_m)
    ends = beam_endpoints(position_xy, yaw_rad, ranges_m, fov_deg)
    hit = ranges_m < range_m * (1 - 1e-6)
    p = np.asarray(position_xy)[:2]
    idx = np.arange(0, len(ranges_m), max(1, every))
    segments = np.stack([np.broadcast_to(p, ends[idx].shape), ends[idx]], axis=1)
    colors = np.where(hit[idx], BEAM_HIT_COLOR, BEAM_MISS_COLOR)
    ax.add_collection(LineCollection(segments, colors=list(colors), linewidths=lw, alpha=0.6,
                                     zorder=3))
    ax.plot(ends[hit, 0], ends[hit, 1], ".", ms=2, color=BEAM_HIT_COLOR, zorder=4)
    ax.plot(*p, "o", color="black", ms=4, zorder=5)


def layout_figure(layout, config=None, title: str | None = None, ranges_m=None) -> Figure:
    """One arena from above (compare Figures 7, 10 and Table 3).

    Args:
      layout: one Layout.
      config: an `EnvConfig` (goal radius and LiDAR settings taken from it), an `ArenaConfig`
        or None (goal radius 1 m).
      ranges_m: optional (num_beams,) LiDAR scan taken at the start, drawn as beams.
    """
    goal_radius, range_m, fov = 1.0, 5.0, 270.0
    if config is not None and hasattr(config, "goal_radius_m"):
        goal_radius, range_m, fov = config.goal_radius_m, config.lidar.range_m, config.lidar.fov_deg
    fig = new_figure(5.5, 5.0)
    ax = fig.add_subplot()
    draw_layout(ax, layout, goal_radius)
    if ranges_m is not None:
        lay = _np_tree(layout)
        draw_scan(ax, lay.start, float(lay.start_yaw), ranges_m, range_m, fov)
    if title:
        ax.set_title(title)
    return fig


# ------------------------------------------------------------------------------- rollouts


def trial_outcomes(outcome: dict) -> np.ndarray:
    """(N,) outcome names ("success", "collision", "timeout") of a Rollout's trials."""
    success = np.asarray(outcome["success"]) > 0
    collision = np.asarray(outcome["collision"]) > 0
    return np.where(success, "success", np.where(collision, "collision", "timeout"))


def _same_geometry(layouts) -> bool:
    """Whether every trial of a batched Layout has the same walls and cylinders."""
    lay = _np_tree(layouts)
    fields = (lay.wall_center, lay.wall_half, lay.wall_yaw, lay.cyl_center, lay.cyl_radius,
              lay.bounds)
    return all(np.allclose(f, f[:1]) for f in fields) and bool(
        np.all(lay.wall_valid == lay.wall_valid[:1]) and np.all(lay.cyl_valid == lay.cyl_valid[:1]))


def trial_path(rollout, trial: int) -> np.ndarray:
    """(t, 2) positions of one trial's first episode, its start prepended."""
    alive = np.asarray(rollout.alive)[:, trial]
    xy = np.asarray(rollout.position)[alive, trial, :2]
    start = np.asarray(rollout.layouts.start)[trial]
    return np.concatenate([start[None], xy], axis=0)


def _legend_outcomes(ax, names: np.ndarray) -> None:

    handles = [Line2D([], [], color=c, label=f"{k} ({int(np.sum(names == k))})")
               for k, c in OUTCOME_COLORS.items()]
    ax.legend(handles=handles, loc="upper left", fontsize=7, framealpha=0.8)


def trajectories_figure(rollout, scenario: str = "", goal_radius_m: float = 1.0,
                        max_panels: int = 12) -> Figure:
    """Every trial's path from above, colored by outcome (compare Figure 14); see `paths_figure`."""
    names = trial_outcomes(rollout.outcome)
    paths = [trial_path(rollout, i) for i in range(len(names))]
    return paths_figure(rollout.layouts, paths, names, scenario, goal_radius_m, max_panels)


def paths_figure(layouts, paths: Sequence[np.ndarray], outcomes: Sequence[str], scenario: str = "",
                 goal_radius_m: float = 1.0, max_panels: int = 12) -> Figure:
    """Paths from above, colored by outcome.

    Trials that share one geometry (the fixed arenas, Table 3) are drawn on one arena with each
    trial's start and goal; trials in different layouts (the randomized environment) get one
    small panel each, for the first `max_panels` trials.

    Args:
      layouts: a batched Layout, trial i's layout at index i (at least len(paths) of them).
      paths: per trial, (t_i, 2) positions in m, start first.
      outcomes: per trial, "success", "collision" or "timeout".
    """
    names = np.asarray(outcomes)
    n = len(paths)
    layouts = jax_tree_slice(layouts, n)
    if _same_geometry(layouts):
        fig = new_figure(6.0, 5.5)
        ax = fig.add_subplot()
        draw_layout(ax, layout_at(layouts, 0), goal_radius_m, show_start=False, show_goal=False)
        goals = np.asarray(layouts.goal)
        unique = np.unique(np.round(goals, 3), axis=0)
        for g in unique:
            ax.add_patch(Circle(g, goal_radius_m, fc=GOAL_COLOR, ec="none",
                                alpha=max(0.03, 0.18 / len(unique)), zorder=1))
        for i, path in enumerate(paths):
            ax.plot(path[:, 0], path[:, 1], lw=0.8, alpha=0.7, color=OUTCOME_COLORS[names[i]], zorder=3)
            ax.plot(*path[0], ".", color=START_COLOR, ms=3, zorder=4)
            ax.plot(*goals[i], "*", color=GOAL_COLOR, ms=4, zorder=4)
        _legend_outcomes(ax, names)
        ax.set_title(f"{scenario}: {n} trials" if scenario else f"{n} trials")
        return fig
    shown = min(n, max_panels)
    cols = min(4, shown)
    rows = int(np.ceil(shown / cols))
    fig = new_figure(3.0 * cols, 2.9 * rows)
    axes = fig.subplots(rows, cols, squeeze=False)
    for i, ax in enumerate(axes.flat):
        if i >= shown:
            ax.set_axis_off()
            continue
        draw_layout(ax, layout_at(layouts, i), goal_radius_m, margin_m=0.3)
        ax.plot(paths[i][:, 0], paths[i][:, 1], lw=1.2, color=OUTCOME_COLORS[names[i]], zorder=3)
        ax.set_title(f"trial {i}: {names[i]}", fontsize=8, color=OUTCOME_COLORS[names[i]])
        ax.tick_params(labelsize=6)
        ax.set_xlabel("")
        ax.set_ylabel("")
    counts = ", ".join(f"{k} {int(np.sum(names == k))}" for k in OUTCOME_COLORS)
    fig.suptitle(f"{scenario + ': ' if scenario else ''}first {shown} of {n} trials ({counts})",
                 fontsize=10)
    return fig


def failures_figure(rollout, class_names: Sequence[str], scenario: str = "",
                    goal_radius_m: float = 1.0, per_class: int = 3) -> Figure:
    """Typical failures: one row per failure class that occurs, the first `per_class` trials
    of that class in their own layouts, each path drawn with its end marked (x).

    Args:
      rollout: an `evaluate.Rollout` whose outcome holds "failure_class" (N,) ints: an index
        into `class_names`, negative for a success.
      class_names: the class names, e.g. `evaluate.FAILURE_CLASSES`.
    """
    classes = np.asarray(rollout.outcome["failure_class"]).astype(int)
    present = [i for i in range(len(class_names)) if np.any(classes == i)]
    if not present:
        raise ValueError("no failed trial to draw")
    rows, cols = len(present), per_class
    fig = new_figure(2.7 * cols, 2.6 * rows)
    axes = fig.subplots(rows, cols, squeeze=False)
    n = len(classes)
    for r, c in enumerate(present):
        trials = np.flatnonzero(classes == c)
        for j, ax in enumerate(axes[r]):
            if j >= len(trials):
                ax.set_axis_off()
                continue
            i = int(trials[j])
            color = OUTCOME_COLORS["collision" if class_names[c].startswith("collision") else "timeout"]
            draw_layout(ax, layout_at(rollout.layouts, i), goal_radius_m, margin_m=0.3)
            path = trial_path(rollout, i)
            ax.plot(path[:, 0], path[:, 1], lw=1.1, color=color, zorder=3)
            ax.plot(*path[-1], "x", color="black", ms=7, mew=1.8, zorder=5)
            ax.set_title(f"{class_names[c]} ({len(trials)}/{n}): trial {i}", fontsize=7)
            ax.tick_params(labelsize=6)
            ax.set_xlabel("")
            ax.set_ylabel("")
    fig.suptitle(f"{scenario + ': ' if scenario else ''}typical failures, by class", fontsize=10)
    return fig


def jax_tree_slice(layouts, n: int):
    """The first n trials of a batched Layout, as numpy."""

    return jax.tree_util.tree_map(lambda a: np.asarray(a)[:n], layouts)


def scan_positions(rollout, trial: int = 0) -> np.ndarray:
    """(T, 2) sensor position of each recorded scan: `ranges[t]` was scanned at the start of
    step t, i.e. where step t - 1 ended (the start for t = 0)."""
    pos = np.asarray(rollout.position)[:, trial, :2]
    start = np.asarray(rollout.layouts.start)[trial]
    return np.concatenate([start[None], pos[:-1]], axis=0)


def _alive_steps(rollout, trial: int) -> int:
    return int(np.sum(np.asarray(rollout.alive)[:, trial]))


def lidar_figure(rollout, instants: Sequence[int] | None = None,
                 lidar_config=None, goal_radius_m: float = 1.0, control_period_s: float = 0.02,
                 scenario: str = "") -> Figure:
    """The LiDAR of one trial: the scans at a few instants drawn in the arena (top row), the
    range of each beam against its angle at those instants, and the share of beams returning
    inside the range along the flight (the paper's "effective utilization", Figure 8).

    It draws trial 0, the one trial whose scans a Rollout records. The heading is the start
    heading: the controller holds yaw, and the Rollout does not record attitude.

    Args:
      instants: step indices to show; default four evenly spaced over the trial's episode.
      lidar_config: a LidarConfig (default 417 beams, 270 degrees, 5 m).
    """

    trial = 0
    cfg = lidar_config or LidarConfig()
    ranges = np.asarray(rollout.ranges)
    steps = max(1, _alive_steps(rollout, trial))
    if instants is None:
        instants = np.unique(np.linspace(0, steps - 1, 4).round().astype(int))
    instants = [int(i) for i in instants]
    positions = scan_positions(rollout, trial)
    layout = layout_at(rollout.layouts, trial)
    yaw = float(layout.start_yaw)
    k = len(instants)
    fig = new_figure(3.0 * k, 6.6)
    grid = fig.add_gridspec(2, k, height_ratios=[1.25, 1.0])
    for j, t in enumerate(instants):
        ax = fig.add_subplot(grid[0, j])
        draw_layout(ax, layout, goal_radius_m, margin_m=0.3)
        path = trial_path(rollout, trial)[: t + 1]
        ax.plot(path[:, 0], path[:, 1], color="0.3", lw=1.0, zorder=3)
        draw_scan(ax, positions[t], yaw, ranges[t], cfg.range_m, cfg.fov_deg)
        util = np.mean(ranges[t] < cfg.range_m * (1 - 1e-6))
        ax.set_title(f"t = {t * control_period_s:.2f} s, {100 * util:.0f} % returns", fontsize=8)
        ax.tick_params(labelsize=6)
    ax = fig.add_subplot(grid[1, : max(1, k // 2)])
    angles = np.degrees(beam_angles_rad(cfg.num_beams, cfg.fov_deg))
    for t in instants:
        ax.plot(angles, ranges[t], lw=0.8, label=f"t = {t * control_period_s:.2f} s")
    ax.axhline(cfg.range_m, color="0.5", ls="--", lw=0.8)
    ax.set_xlabel("beam angle from the heading (deg)")
    ax.set_ylabel("range (m)")
    ax.legend(fontsize=7)
    ax = fig.add_subplot(grid[1, max(1, k // 2):]) if k > 1 else None
    if ax is not None:
        util = np.mean(ranges[:steps] < cfg.range_m * (1 - 1e-6), axis=-1)
        ax.plot(np.arange(steps) * control_period_s, 100 * util, color="tab:blue", lw=1.0)
        ax.set_ylim(0, 105)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("beams returning within range (%)")
        ax.set_title(f"mean {100 * util.mean():.0f} %", fontsize=8)
    fig.suptitle(f"LiDAR, {scenario + ', ' if scenario else ''}trial {trial}", fontsize=10)
    return fig


def timeseries_figure(rollout, trial: int = 0, control_period_s: float = 0.02,
                      scenario: str = "", goal_radius_m: float = 1.0) -> Figure:
    """Position and velocity of one trial over time (compare Figures 12 and 13): x, y, z with
    the goal's x and y dashed, then vx, vy and the horizontal speed."""
    steps = max(1, _alive_steps(rollout, trial))
    t = np.arange(1, steps + 1) * control_period_s
    pos = np.asarray(rollout.position)[:steps, trial]
    vel = np.asarray(rollout.velocity)[:steps, trial]
    goal = np.asarray(rollout.layouts.goal)[trial]
    outcome = trial_outcomes(rollout.outcome)[trial]
    fig = new_figure(7.0, 5.5)
    ax_p, ax_v = fig.subplots(2, 1, sharex=True)
    for i, (name, color) in enumerate((("x", "tab:blue"), ("y", "tab:orange"))):
        ax_p.plot(t, pos[:, i], color=color, label=name)
        ax_p.axhline(goal[i], color=color, ls="--", lw=0.8, label=f"goal {name}")
    ax_p.plot(t, pos[:, 2], color="tab:gray", label="z")
    dist = np.linalg.norm(pos[:, :2] - goal, axis=-1)
    inside = dist < goal_radius_m
    if inside.any():
        ax_p.axvline(t[np.argmax(inside)], color=GOAL_COLOR, lw=0.8, ls=":", label="goal reached")
    ax_p.set_ylabel("position (m)")
    ax_p.legend(fontsize=7, ncol=3)
    ax_v.plot(t, vel[:, 0], color="tab:blue", label="vx")
    ax_v.plot(t, vel[:, 1], color="tab:orange", label="vy")
    ax_v.plot(t, np.linalg.norm(vel[:, :2], axis=-1), color="black", lw=1.0, label="speed")
    ax_v.set_xlabel("time (s)")
    ax_v.set_ylabel("velocity (m/s)")
    ax_v.legend(fontsize=7, ncol=3)
    fig.suptitle(f"{scenario + ', ' if scenario else ''}trial {trial}: {outcome}", fontsize=10)
    return fig


def scenarios_figure(rollouts: dict, kind: str = "trajectories", trial: int = 0,
                     goal_radius_m: float = 1.0, control_period_s: float = 0.02) -> Figure:
    """One panel per scenario, e.g. Table 3's env1..env4 (compare Figures 12-14).

    Args:
      rollouts: scenario name -> Rollout.
      kind: "trajectories" (every trial's path in trial 0's layout, from above), "position"
        (x and y of `trial` over time, the goal's dashed) or "velocity" (vx, vy and speed).
    """
    if kind not in ("trajectories", "position", "velocity"):
        raise ValueError(f"kind must be trajectories, position or velocity (got {kind!r})")
    names = list(rollouts)
    cols = min(2, len(names))
    rows = int(np.ceil(len(names) / cols))
    fig = new_figure(4.2 * cols, (4.0 if kind == "trajectories" else 2.8) * rows)
    axes = fig.subplots(rows, cols, squeeze=False)
    for ax in axes.flat[len(names):]:
        ax.set_axis_off()
    for ax, name in zip(axes.flat, names):
        rollout = rollouts[name]
        outcomes = trial_outcomes(rollout.outcome)
        if kind == "trajectories":
            draw_layout(ax, layout_at(rollout.layouts, 0), goal_radius_m, margin_m=0.3)
            for i in range(len(outcomes)):
                path = trial_path(rollout, i)
                ax.plot(path[:, 0], path[:, 1], lw=1.0, alpha=0.8, color=OUTCOME_COLORS[outcomes[i]],
                        zorder=3)
            counts = ", ".join(f"{k} {int(np.sum(outcomes == k))}" for k in OUTCOME_COLORS
                               if np.any(outcomes == k))
            ax.set_title(f"{name}: {counts}", fontsize=9)
            continue
        steps = max(1, _alive_steps(rollout, trial))
        t = np.arange(1, steps + 1) * control_period_s
        if kind == "position":
            pos = np.asarray(rollout.position)[:steps, trial]
            goal = np.asarray(rollout.layouts.goal)[trial]
            for i, (axis, color) in enumerate((("x", "tab:blue"), ("y", "tab:orange"))):
                ax.plot(t, pos[:, i], color=color, label=axis)
                ax.axhline(goal[i], color=color, ls="--", lw=0.8)
            ax.set_ylabel("position (m)")
        else:
            vel = np.asarray(rollout.velocity)[:steps, trial]
            ax.plot(t, vel[:, 0], color="tab:blue", label="vx")
            ax.plot(t, vel[:, 1], color="tab:orange", label="vy")
            ax.plot(t, np.linalg.norm(vel[:, :2], axis=-1), color="black", lw=0.8, label="speed")
            ax.set_ylabel("velocity (m/s)")
        ax.set_xlabel("time (s)")
        ax.set_title(f"{name}, trial {trial}: {outcomes[trial]}", fontsize=9)
        ax.legend(fontsize=7)
    return fig


def evaluation_figures(rollout, scenario: str, out_dir: str | Path, env_config=None) -> list[Path]:
    """Write the figures of one evaluated scenario into out_dir and return their paths:
    `<scenario>_trajectories.png`, `<scenario>_lidar.png`, `<scenario>_timeseries.png`."""

    cfg = env_config or EnvConfig()
    out_dir = Path(out_dir)
    figures = {
        "trajectories": trajectories_figure(rollout, scenario, cfg.goal_radius_m),
        "lidar": lidar_figure(rollout, lidar_config=cfg.lidar, goal_radius_m=cfg.goal_radius_m,
                              control_period_s=cfg.control_period_s, scenario=scenario),
        "timeseries": timeseries_figure(rollout, 0, cfg.control_period_s, scenario, cfg.goal_radius_m),
    }
    return [save(fig, out_dir / f"{scenario}_{name}.png") for name, fig in figures.items()]


# ------------------------------------------------------------------------ experiment charts


def comparison_figure(groups: Sequence[str], ours: Sequence[float], ours_ci=None,
                      paper: Sequence | None = None, ylabel: str = "success (%)",
                      title: str = "", ours_label: str = "ours", paper_label: str = "paper",
                      per_seed: Sequence[Sequence[float]] | None = None,
                      ylim: tuple[float, float] = (0, 100)) -> Figure:
    """Bars of our figures beside the paper's, one pair per group (e.g. training arena).

    Args:
      ours: (G,) values in the units of `ylabel`; ours_ci: (G, 2) interval bounds or None.
      paper: (G,) values, (lo, hi) ranges (drawn as a bar spanning the range) or None entries.
      per_seed: optional (G, S) per-seed values drawn as dots on our bars.
    """
    x = np.arange(len(groups))
    width = 0.38
    fig = new_figure(max(4.5, 1.4 * len(groups) + 1.5), 3.8)
    ax = fig.add_subplot()
    ours = np.asarray(ours, float)
    yerr = None
    if ours_ci is not None:
        ci = np.asarray(ours_ci, float)
        yerr = np.stack([ours - ci[:, 0], ci[:, 1] - ours])
    ax.bar(x - width / 2, ours, width, yerr=yerr, capsize=3, color="tab:blue", label=ours_label)
    if per_seed is not None:
        for xi, vals in zip(x, per_seed):
            ax.plot(np.full(len(vals), xi - width / 2), vals, "k.", ms=4, zorder=3)
    if paper is not None:
        labelled = False
        for xi, value in zip(x, paper):
            if value is None:
                continue
            lo, hi = (value, value) if np.isscalar(value) else value
            kwargs = {} if labelled else {"label": paper_label}
            if hi > lo:
                ax.bar(xi + width / 2, hi - lo, width, bottom=lo, color="tab:gray", alpha=0.6, **kwargs)
            else:
                ax.bar(xi + width / 2, hi, width, color="tab:gray", alpha=0.6, **kwargs)
            labelled = True
    ax.set_xticks(x, groups)
    ax.set_ylabel(ylabel)
    ax.set_ylim(*ylim)
    if title:
        ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    return fig


def heatmap_figure(rows: Sequence[str], cols: Sequence[str], values, title: str = "",
                   xlabel: str = "evaluated in", ylabel: str = "trained in",
                   fmt: str = "{:.0f} %", scale: float = 100.0) -> Figure:
    """A rows x cols grid of rates in [0, 1] (shown as percent), e.g. train arena x test arena."""
    v = np.asarray(values, float)
    fig = new_figure(1.2 * len(cols) + 2.0, 0.8 * len(rows) + 1.6)
    ax = fig.add_subplot()
    ax.imshow(v, vmin=0.0, vmax=1.0, cmap="Greens", aspect="auto")
    for i in range(len(rows)):
        for j in range(len(cols)):
            if np.isfinite(v[i, j]):
                ax.text(j, i, fmt.format(scale * v[i, j]), ha="center", va="center", fontsize=8,
                        color="white" if v[i, j] > 0.6 else "black")
    ax.set_xticks(range(len(cols)), cols)
    ax.set_yticks(range(len(rows)), rows)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title, fontsize=10)
    return fig


def traces_figure(series: dict, dt_s: float = 0.02, ylabel: str = "beams returning (%)",
                  title: str = "", scale: float = 100.0, bands: dict | None = None) -> Figure:
    """Curves over time, one per name: {name: (T,) or (T, N) values, NaN where absent}; with
    (T, N) the mean over N is drawn with its 10-90 % band. `bands` {name: (lo, hi)} draws a
    horizontal reference band (e.g. the paper's range) in the curve's color."""
    fig = new_figure(6.5, 3.8)
    ax = fig.add_subplot()
    for k, (name, values) in enumerate(series.items()):
        color = f"C{k}"
        v = scale * np.asarray(values, float)
        t = np.arange(v.shape[0]) * dt_s
        if v.ndim == 2:
            ok = np.isfinite(v).any(axis=1)
            mean = np.nanmean(v[ok], axis=1)
            lo, hi = np.nanpercentile(v[ok], [10, 90], axis=1)
            ax.fill_between(t[ok], lo, hi, color=color, alpha=0.2, lw=0)
            ax.plot(t[ok], mean, color=color, label=name)
        else:
            ax.plot(t, v, color=color, label=name)
        if bands and name in bands:
            lo, hi = bands[name]
            ax.axhspan(scale * lo, scale * hi, color=color, alpha=0.08, lw=0)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    return fig
