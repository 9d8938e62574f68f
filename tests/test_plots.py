"""Figures of mjxnav.viz.plots, on synthetic data (no training)."""

import jax
import numpy as np
import pytest

from mjxnav.sim import arena
from mjxnav import evaluation
from mjxnav.viz import plots
from helpers.images import assert_png
from mjxnav.config import ArenaConfig, EnvConfig
from mjxnav.scenarios import names as scenario_names

T, N = 24, 3


def _synthetic_rollout(scenario: str, trials: int = N) -> evaluation.Rollout:
    """Straight flights from start toward goal; trial 1 ends early (a collision)."""
    layouts = evaluation.scenario_layouts(scenario, trials, 0, ArenaConfig())
    start = np.asarray(layouts.start)
    goal = np.asarray(layouts.goal)
    frac = (np.arange(1, T + 1) / T)[:, None, None]
    xy = start[None] + frac * (goal - start)[None]
    position = np.concatenate([xy, np.ones((T, trials, 1))], axis=-1)
    velocity = np.gradient(position, 0.02, axis=0)
    alive = np.ones((T, trials), bool)
    alive[T // 2:, 1] = False
    ranges = np.random.default_rng(0).uniform(0.5, 5.0, (T, 417)).astype(np.float32)
    ranges[:, ::3] = 5.0
    outcome = {"success": np.array([1.0, 0.0, 0.0][:trials] + [0.0] * max(0, trials - 3)),
               "collision": np.array([0.0, 1.0, 0.0][:trials] + [0.0] * max(0, trials - 3))}
    return evaluation.Rollout(layouts=layouts, position=position, velocity=velocity, alive=alive,
                            ranges=ranges, outcome=outcome)


@pytest.mark.slow
def test_draw_layout_every_scenario():
    for name in scenario_names():
        layout = arena.scenario(name, jax.random.PRNGKey(3))
        fig = plots.new_figure()
        ax = fig.add_subplot()
        plots.draw_layout(ax, layout)
        lay = jax.tree_util.tree_map(np.asarray, layout)
        # One patch per valid wall and cylinder, plus the flight region and the goal region.
        assert len(ax.patches) == lay.wall_valid.sum() + lay.cyl_valid.sum() + 2, name
        (x0, y0), (x1, y1) = lay.bounds
        assert ax.get_xlim()[0] < x0 and ax.get_xlim()[1] > x1
    batch = evaluation.scenario_layouts("6x6", 2, 0, ArenaConfig())
    with pytest.raises(ValueError, match="one layout"):
        plots.draw_layout(plots.new_figure().add_subplot(), batch)


def test_layout_figure_with_scan(tmp_path):
    from mjxnav.sim import lidar

    layout = arena.scenario("random", jax.random.PRNGKey(1))
    ranges = lidar.scan(layout, layout.start, layout.start_yaw)
    fig = plots.layout_figure(layout, EnvConfig(), "random", ranges_m=np.asarray(ranges))
    assert_png(plots.save(fig, tmp_path / "layout.png"))


def test_beam_endpoints_match_lidar_angles():
    from mjxnav.sim import lidar

    angles = plots.beam_angles_rad(417, 270.0)
    np.testing.assert_allclose(angles, np.asarray(lidar.beam_angles()), atol=1e-6)
    ends = plots.beam_endpoints([1.0, 2.0], np.pi / 2, np.full(417, 2.0))
    np.testing.assert_allclose(ends[208], [1.0, 4.0], atol=1e-9)  # the middle beam looks forward


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["6x6"])
def test_evaluation_figures_written(tmp_path, scenario):
    import matplotlib.pyplot as plt

    before = plt.get_fignums()
    paths = plots.evaluation_figures(_synthetic_rollout(scenario), scenario, tmp_path, EnvConfig())
    assert [p.name for p in paths] == [f"{scenario}_{k}.png" for k in ("trajectories", "lidar", "timeseries")]
    for p in paths:
        assert_png(p)
    assert plt.get_fignums() == before, "plots must not leave figures in pyplot"


def test_scan_positions_lag_one_step():
    rollout = _synthetic_rollout("6x6")
    pos = plots.scan_positions(rollout, 0)
    np.testing.assert_allclose(pos[0], np.asarray(rollout.layouts.start)[0])
    np.testing.assert_allclose(pos[1:], np.asarray(rollout.position)[:-1, 0, :2])


@pytest.mark.slow
def test_experiment_charts(tmp_path):
    rollouts = {name: _synthetic_rollout("6x6", 2) for name in ("env1", "env2", "env3")}
    for kind in ("trajectories", "position", "velocity"):
        assert_png(plots.save(plots.scenarios_figure(rollouts, kind), tmp_path / f"{kind}.png"))
    with pytest.raises(ValueError):
        plots.scenarios_figure(rollouts, "speed")
    fig = plots.comparison_figure(["6x6", "9x9", "open"], [20, 10, 0], [[10, 30], [5, 18], [0, 4]],
                                  [65, (70, 90), None], per_seed=[[18, 22], [9, 11], [0, 0]])
    assert_png(plots.save(fig, tmp_path / "bars.png"))
    fig = plots.heatmap_figure(["a", "b"], ["x", "y", "z"], [[0.1, 0.5, 1.0], [0.0, np.nan, 0.3]])
    assert_png(plots.save(fig, tmp_path / "heat.png"))
    traces = np.random.default_rng(1).uniform(0.4, 1.0, (50, 4))
    traces[30:, 0] = np.nan
    fig = plots.traces_figure({"6x6": traces, "single": traces[:, 1]}, bands={"6x6": (0.95, 1.0)})
    assert_png(plots.save(fig, tmp_path / "traces.png"))
    rollout = _synthetic_rollout("random", 3)
    paths = [plots.trial_path(rollout, i) for i in range(3)]
    fig = plots.paths_figure(rollout.layouts, paths, ["success", "collision", "timeout"])
    assert_png(plots.save(fig, tmp_path / "paths.png"))
