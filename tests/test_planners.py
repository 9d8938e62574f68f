"""The reference planners of mjxnav.evaluation.planners: the distance field against a plain-Python
Dijkstra, the privileged planner flying random layouts, the LiDAR planner's blindness to the
layout, and `python -m mjxnav.evaluate --planner` end to end (rigid backend, tiny sizes)."""

import heapq
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxnav import evaluation
from mjxnav.cli import evaluate as evaluate_cli
from mjxnav.evaluation import planners
from mjxnav.config import ArenaConfig, EnvConfig
from mjxnav.task.env import NavEnv

CFG = EnvConfig(backend="rigid")


def _dijkstra(blocked, cost, cell, goal):
    """Reference cost-to-go on the 8-connected grid, with distance_field's seeds and weights."""
    g = blocked.shape[0]
    dist = np.full((g, g), np.inf)
    heap = []
    for i in range(g):
        for j in range(g):
            d = math.hypot(i * cell - goal[0], j * cell - goal[1])
            if not blocked[i, j] and d <= 1.5 * cell:
                dist[i, j] = d
                heap.append((d, i, j))
    heapq.heapify(heap)
    while heap:
        d, i, j = heapq.heappop(heap)
        if d > dist[i, j]:
            continue
        for di, dj in planners._OFFSETS:
            a, b = i + di, j + dj
            if 0 <= a < g and 0 <= b < g and not blocked[a, b]:
                nd = d + cell * math.hypot(di, dj) * 0.5 * (cost[i, j] + cost[a, b])
                if nd < dist[a, b]:
                    dist[a, b] = nd
                    heapq.heappush(heap, (nd, a, b))
    return dist


@pytest.mark.slow
def test_distance_field_matches_dijkstra(fresh_seed):
    rng = np.random.default_rng(fresh_seed)  # fresh obstacles every run
    for _ in range(3):
        g, cell = 14, 0.1
        blocked = rng.random((g, g)) < 0.3
        cost = 1.0 + 3.0 * rng.random((g, g))
        gi, gj = rng.integers(0, g, 2)
        blocked[gi, gj] = False
        goal = np.array([gi * cell, gj * cell]) + rng.uniform(-0.3, 0.3, 2) * cell
        grid = planners.Grid(origin=jnp.zeros(2), cell_m=jnp.float32(cell),
                             blocked=jnp.asarray(blocked), cost=jnp.asarray(cost, jnp.float32))
        got = np.asarray(planners.distance_field(grid, jnp.asarray(goal, jnp.float32)))
        want = _dijkstra(blocked, cost, cell, goal)
        reachable = np.isfinite(want)
        np.testing.assert_allclose(got[reachable], want[reachable], rtol=1e-5, atol=1e-5)
        assert np.all(got[~reachable] == planners._BIG)


@pytest.mark.slow
def test_occupancy_grid_blocks_obstacles_and_the_outside():
    layout = evaluation.scenario_layouts("env1", 1, 0, ArenaConfig())
    layout = jax.tree_util.tree_map(lambda a: a[0], layout)
    grid = planners.occupancy_grid(layout, 61, 0.3, 0.4, 5.0)  # 0.1 m cells over the 6 m room
    centers = np.asarray(planners.cell_centers(grid.origin, grid.cell_m, 61))
    blocked = np.asarray(grid.blocked)
    near_cylinder = np.linalg.norm(centers - np.array([0.25, 0.0]), axis=-1) < 0.55
    assert blocked[near_cylinder].all()
    assert blocked[0].all() and blocked[-1].all()  # the room's walls
    assert not blocked[np.linalg.norm(centers - np.array([-2.0, 0.0]), axis=-1) < 0.3].any()


@pytest.mark.slow
def test_privileged_planner_reaches_the_goal():
    layouts = evaluation.scenario_layouts("random", 6, 11, ArenaConfig())
    env = NavEnv(CFG)
    summaries, rollouts = evaluation.evaluate(planners.make("privileged", CFG), ("random",), 6, 11,
                                            env=env)
    s = summaries["random"]
    assert s["success_rate"] == 1.0, np.asarray(rollouts["random"].outcome["failure_class"])
    assert s["time_to_goal_s"] < CFG.episode_steps * CFG.control_period_s
    np.testing.assert_allclose(np.asarray(rollouts["random"].layouts.goal), np.asarray(layouts.goal))


@pytest.mark.slow
def test_lidar_planner_never_reads_the_layout():
    env = NavEnv(CFG)
    layouts = evaluation.scenario_layouts("random", 4, 2, ArenaConfig())
    state = jax.jit(jax.vmap(env.reset_to))(layouts, jax.random.split(jax.random.PRNGKey(0), 4))
    # A few steps in, so that the scans see walls and the mode may have changed.
    planner = planners.make("lidar", CFG)
    act = jax.jit(planner.act)
    step = jax.jit(jax.vmap(env.step))
    carry = planner.init(None, layouts, state.obs)
    for _ in range(3):
        action, carry = act(None, carry, state.obs, state.info, jax.random.PRNGKey(1))
        state = step(state, action)
    leaves, treedef = jax.tree_util.tree_flatten(state.info["nav"].layout)
    keys = jax.random.split(jax.random.PRNGKey(7), len(leaves))
    garbage = jax.tree_util.tree_unflatten(treedef, [
        jax.random.normal(k, x.shape).astype(x.dtype) * 100 if x.dtype != bool else ~x
        for k, x in zip(keys, leaves)])
    info = {**state.info, "nav": state.info["nav"].replace(
        layout=garbage, prev_xy=state.info["nav"].prev_xy + 50.0)}
    a1, c1 = act(None, carry, state.obs, state.info, jax.random.PRNGKey(2))
    a2, c2 = act(None, carry, state.obs, info, jax.random.PRNGKey(3))
    np.testing.assert_array_equal(np.asarray(a1), np.asarray(a2))
    jax.tree_util.tree_map(np.testing.assert_array_equal, c1, c2)
    init2 = planner.init(None, garbage, state.obs)
    jax.tree_util.tree_map(np.testing.assert_array_equal, init2, planner.init(None, layouts, state.obs))
    assert np.all(np.abs(np.asarray(a1)) <= 1.0)


def test_free_distances_of_a_wall():
    # A wall of points at x = 2: straight ahead the 0.3 m disc travels 1.7 m; sideways, all range.
    ys = np.linspace(-5, 5, 201)
    points = jnp.asarray(np.stack([np.full_like(ys, 2.0), ys], -1), jnp.float32)
    dirs = jnp.asarray([[1.0, 0.0], [0.0, 1.0], [math.sqrt(0.5), math.sqrt(0.5)]], jnp.float32)
    free = np.asarray(planners.free_distances(points, jnp.ones(len(ys), bool), dirs, 0.3, 5.0))
    np.testing.assert_allclose(free[:2], [1.7, 5.0], atol=1e-3)
    np.testing.assert_allclose(free[2], 1.7 * math.sqrt(2), atol=0.05)


@pytest.mark.slow
def test_planner_cli(tmp_path):
    out = tmp_path / "lidar"
    code = evaluate_cli.main(["--planner", "lidar", "--backend", "rigid", "--scenarios", "env2,env1",
                          "--trials", "2", "--jitter-m", "0.3", "--out", str(out), "--no-figures"])
    assert code == 0
    doc = json.loads((out / "results.json").read_text())
    assert doc["policy"] == "planner:lidar" and doc["planner"]["name"] == "lidar"
    assert doc["backend"] == "rigid"
    for s in doc["scenarios"].values():
        failed = sum(v for k, v in s.items() if k.startswith("failure/") and k.endswith("_rate"))
        assert failed == pytest.approx(1 - s["success_rate"])
    assert evaluate_cli.main(["--planner", "moon"]) == 2
