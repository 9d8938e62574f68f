"""Arenas: determinism, bounds, start/goal placement, MJCF export and the batched model."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mjxnav.sim import arena
from mjxnav.config import ArenaConfig
from mjxnav.scenarios import names as scenario_names

CFG = ArenaConfig()
RANDOMIZED = ("6x6", "9x9", "12x12", "open", "random", "random-dense")


def _batch(name, n, seed):
    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    return jax.jit(jax.vmap(lambda k: arena.scenario(name, k, CFG)))(keys)


@pytest.fixture
def seed(fresh_seed):
    return fresh_seed


@pytest.mark.slow
@pytest.mark.parametrize("name", RANDOMIZED)
def test_same_key_same_layout(name):
    a = arena.scenario(name, jax.random.PRNGKey(7))
    b = arena.scenario(name, jax.random.PRNGKey(7))
    c = arena.scenario(name, jax.random.PRNGKey(8))
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(x, y)
    assert not np.allclose(a.start, c.start)


@pytest.mark.parametrize("name", scenario_names())
def test_shapes_and_dtypes(name):
    lay = arena.scenario(name, jax.random.PRNGKey(0))
    assert lay.wall_center.shape == (CFG.max_walls, 2)
    assert lay.cyl_center.shape == (CFG.max_cylinders, 2)
    assert lay.wall_valid.dtype == jnp.bool_ and lay.start.dtype == jnp.float32
    assert all(np.isfinite(np.asarray(x, float)).all() for x in jax.tree_util.tree_leaves(lay))


@pytest.mark.slow
@pytest.mark.parametrize("name", RANDOMIZED)
def test_placement_rules(name, seed):
    lays = _batch(name, 512, seed)
    dist = jax.vmap(arena.distance_to_obstacles)
    margin = CFG.vehicle_radius_m + CFG.clearance_m - 1e-4
    assert np.all(dist(lays, lays.start) >= margin), "start too close to an obstacle"
    assert np.all(dist(lays, lays.goal) >= margin), "goal too close to an obstacle"
    assert np.all(jax.vmap(arena.in_bounds)(lays, lays.start))
    assert np.all(jax.vmap(arena.in_bounds)(lays, lays.goal))
    # Opposite sides of the interior wall.
    assert np.all(lays.start[:, 0] < lays.gap[:, 0]) and np.all(lays.goal[:, 0] > lays.gap[:, 0])
    sep = np.linalg.norm(lays.goal - lays.start, axis=-1)
    assert np.all(sep >= CFG.min_start_goal_distance_m - 1e-4)
    # The opening is wider than the vehicle.
    assert np.all(lays.gap[:, 2] - lays.gap[:, 1] > 2 * CFG.vehicle_radius_m)
    # Valid walls lie within the flight region grown by one wall thickness.
    lo = lays.bounds[:, 0][:, None] - CFG.wall_thickness_m - 1e-4
    hi = lays.bounds[:, 1][:, None] + CFG.wall_thickness_m + 1e-4
    w_lo, w_hi = lays.wall_center - lays.wall_half, lays.wall_center + lays.wall_half
    inside = np.all((w_lo >= lo) & (w_hi <= hi), axis=-1)
    assert np.all(inside | ~np.asarray(lays.wall_valid))


@pytest.mark.parametrize("name", ("random", "random-dense"))
def test_random_cylinders_and_sizes(name, seed):
    lays = _batch(name, 512, seed + 1)
    n = np.asarray(lays.cyl_valid.sum(-1))
    if name == "random":
        assert n.min() >= 0 and n.max() <= CFG.random_num_cylinders and len(np.unique(n)) > 1
    else:  # every draw asks for random_num_cylinders..max_cylinders; placement may leave a few out
        assert n.max() <= CFG.max_cylinders and n.max() > CFG.random_num_cylinders
        assert np.mean(n) > CFG.random_num_cylinders + 1, "dense layouts should hold more cylinders"
    size = lays.bounds[:, 1] - lays.bounds[:, 0]
    lo, hi = CFG.random_size_range_m
    assert np.all(size >= lo - 1e-4) and np.all(size <= hi + 1e-4)
    assert np.ptp(size) > 2.0, "enclosure sizes should vary"
    # Cylinders keep a passage wider than the vehicle to each other and clear the gap's wall.
    c, v = np.asarray(lays.cyl_center), np.asarray(lays.cyl_valid)
    for i in range(len(c)):
        pts = c[i][v[i]]
        d = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(len(pts)) * 1e9
        assert np.all(d >= 2 * CFG.cylinder_radius_m + 2 * CFG.vehicle_radius_m)
        assert np.all(np.abs(pts[:, 0] - lays.gap[i, 0]) > CFG.cylinder_radius_m + 2 * CFG.vehicle_radius_m)


@pytest.mark.slow
def test_dense_layouts_differ_from_random_only_in_cylinders(seed):
    """random-dense draws the enclosure, wall, gap, start and goal of random's layout of the same
    key, and more cylinders."""
    plain, dense = _batch("random", 256, seed), _batch("random-dense", 256, seed)
    for field in ("wall_center", "wall_half", "wall_valid", "start", "goal", "gap", "bounds"):
        np.testing.assert_array_equal(getattr(plain, field), getattr(dense, field), err_msg=field)
    assert dense.cyl_valid.sum() > 2 * plain.cyl_valid.sum()


def test_table3_as_printed():
    e1 = arena.scenario("env1")
    np.testing.assert_allclose(e1.start, [-2.0, 0.0])
    np.testing.assert_allclose(e1.goal, [2.0, 0.0])
    np.testing.assert_allclose(e1.cyl_center[e1.cyl_valid], [[0.25, 0.0], [0.25, 0.6]])
    np.testing.assert_allclose(e1.cyl_radius[e1.cyl_valid], 0.3)
    assert not bool(e1.has_gap) and int(e1.wall_valid.sum()) == 4
    for name, x, lo, hi in (("env2", 0.5, -0.5, 1.0), ("env3", 0.5, -0.5, 1.0), ("env4", 0.25, -1.5, 0.0)):
        lay = arena.scenario(name)
        np.testing.assert_allclose(lay.gap, [x, lo, hi])
        # A point in the opening is free, a point on the wall beside it is not.
        assert float(arena.distance_to_obstacles(lay, jnp.array([x, (lo + hi) / 2]))) > 0.5
        assert float(arena.distance_to_obstacles(lay, jnp.array([x, hi + 0.3]))) < 0
    np.testing.assert_allclose(arena.scenario("env2").start, [-1.5, -1.0])
    np.testing.assert_allclose(arena.scenario("env4").goal, [2.0, 0.0])


def test_figure7_opening():
    for name, half in (("6x6", 3.0), ("9x9", 4.5), ("12x12", 6.0)):
        lay = arena.scenario(name)
        np.testing.assert_allclose(lay.bounds, [[-half, -half], [half, half]])
        np.testing.assert_allclose(lay.gap, [1.0, 0.5, 2.0])
        assert float(arena.distance_to_obstacles(lay, jnp.array([1.0, 1.25]))) > 0.7
        assert float(arena.distance_to_obstacles(lay, jnp.array([1.0, 0.0]))) < 0
    open_ = arena.scenario("open")
    assert int(open_.wall_valid.sum()) == 2
    assert float(open_.bounds[1, 0]) == CFG.open_bounds_m / 2


@pytest.mark.parametrize("name", scenario_names())
def test_mjcf_loads_in_c_mujoco(name):
    lay = arena.scenario(name, jax.random.PRNGKey(1))
    model = mujoco.MjModel.from_xml_string(arena.to_mjcf(lay))
    ids = arena.obstacle_geom_ids(model)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    pos, size, _ = (np.asarray(a) for a in arena.geom_arrays(lay))
    np.testing.assert_allclose(data.geom_xpos[ids], pos, atol=1e-5)
    # The vehicle starts at the layout's start, at the flight height.
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, arena.VEHICLE_BODY)
    np.testing.assert_allclose(data.xpos[body], [*np.asarray(lay.start), 1.0], atol=1e-6)
    n_cyl = int(lay.cyl_valid.sum())
    cyl_ids = ids[CFG.max_walls:]
    assert int((data.geom_xpos[cyl_ids, 2] > 0).sum()) == n_cyl


@pytest.mark.slow
def test_batched_model_carries_each_layout(seed):
    base = mujoco.MjModel.from_xml_string(arena.to_mjcf(arena.empty_layout()))
    ids = arena.obstacle_geom_ids(base)
    model = mjx.put_model(base)
    lays = _batch("random", 4, seed + 2)
    batched, in_axes = arena.batched_model(model, lays, ids)
    assert batched.geom_pos.shape == (4, base.ngeom, 3)
    data = mjx.make_data(model)
    xpos = jax.jit(jax.vmap(lambda m: mjx.kinematics(m, data).geom_xpos, in_axes=(in_axes,)))(batched)
    for i in range(4):
        lay = jax.tree_util.tree_map(lambda x: x[i], lays)
        pos, size, quat = arena.geom_arrays(lay)
        np.testing.assert_allclose(xpos[i][ids], pos, atol=1e-5)
        np.testing.assert_allclose(batched.geom_size[i][ids], size)
        # The C model built from the same layout agrees with the batched one.
        c_model = mujoco.MjModel.from_xml_string(arena.to_mjcf(lay))
        np.testing.assert_allclose(c_model.geom_size[ids], size, atol=1e-5)


def test_mixture_sampler():
    draw = jax.jit(jax.vmap(arena.sampler("6x6:1,12x12:1")))
    lays = draw(jax.random.split(jax.random.PRNGKey(0), 64))
    sides = np.round(np.asarray(lays.bounds[:, 1, 0] * 2))
    assert set(sides) == {6.0, 12.0}


@pytest.mark.parametrize("kwargs,field", [
    (dict(max_cylinders=2, random_num_cylinders=4), "random_num_cylinders"),
    (dict(cylinder_radius_m=0.0), "cylinder_radius_m"),
    (dict(wall_thickness_m=-1.0), "wall_thickness_m"),
    (dict(random_size_range_m=(2.0, 3.0)), "random_size_range_m"),
    (dict(random_gap_width_range_m=(0.3, 1.0)), "random_gap_width_range_m"),
])
def test_bad_config_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        arena.scenario("random", jax.random.PRNGKey(0), ArenaConfig(**kwargs))


def test_unknown_scenario():
    with pytest.raises(ValueError, match="scenario must be one of"):
        arena.scenario("7x7")


def _reachable(free, start, goal):
    """Whether goal (B, 2) cell indices can be reached from start over 4-connected free cells
    (B, n, n): a flood fill, NumPy, no shared code with the package."""
    b = np.arange(len(free))
    reach = np.zeros_like(free)
    reach[b, start[:, 0], start[:, 1]] = True
    reach &= free
    while True:
        grow = reach.copy()
        grow[:, 1:] |= reach[:, :-1]
        grow[:, :-1] |= reach[:, 1:]
        grow[:, :, 1:] |= reach[:, :, :-1]
        grow[:, :, :-1] |= reach[:, :, 1:]
        grow &= free
        if np.array_equal(grow, reach):
            return reach[b, goal[:, 0], goal[:, 1]]
        reach = grow


@pytest.mark.slow
def test_random_layouts_can_be_flown(seed):
    """Fresh random layouts: on a 5 cm grid, the cells where the vehicle's footprint plus 5 cm
    touches nothing and stays in bounds connect the start to the goal (over 1000 layouts, 100 %
    with 5 cm, 99.9 % with 10 cm, 99.1 % with 20 cm were measured)."""
    lays = _batch("random", 48, seed + 2)
    h, half = 0.05, max(CFG.random_size_range_m) / 2
    xs = np.arange(-half + h / 2, half, h, dtype=np.float32)
    pts = jnp.asarray(np.stack(np.meshgrid(xs, xs, indexing="ij"), -1).reshape(-1, 2))

    @jax.jit
    def clearance(lay):
        d = jax.vmap(lambda p: arena.distance_to_obstacles(lay, p))(pts)
        return jnp.where(jax.vmap(lambda p: arena.in_bounds(lay, p))(pts), d, -1.0)

    free = np.asarray(jax.vmap(clearance)(lays)).reshape(-1, len(xs), len(xs))
    free = free >= CFG.vehicle_radius_m + 0.05
    cell = lambda p: np.clip(np.round((np.asarray(p) + half - h / 2) / h).astype(int), 0, len(xs) - 1)
    start, goal = cell(lays.start), cell(lays.goal)
    assert free[np.arange(len(free)), start[:, 0], start[:, 1]].all()
    assert _reachable(free, start, goal).all()


@pytest.mark.slow
@pytest.mark.parametrize("name", ("random", "open", "env4"))
def test_path_distance_matches_brute_force(name, seed):
    """The shortest path through the gap against a brute-force search over 20,001 crossing
    points of each window, on fresh random layouts and points on either side of the wall."""
    n = 64 if name != "env4" else 16
    lays = _batch(name, n, seed) if name != "env4" else jax.tree.map(
        lambda x: jnp.stack([x] * n), arena.scenario(name))
    rng = np.random.default_rng(seed)
    lo_b, hi_b = np.asarray(lays.bounds[:, 0]), np.asarray(lays.bounds[:, 1])
    points = lo_b + rng.uniform(size=(n, 2)) * (hi_b - lo_b)
    margin = float(rng.uniform(0.0, 0.4))
    got = np.asarray(jax.jit(jax.vmap(lambda l, p: arena.path_distance(l, p, margin)))(lays, jnp.asarray(points, jnp.float32)))
    lo, hi, valid = jax.vmap(lambda l: arena.crossing_windows(l, margin))(lays)
    for i in range(n):
        p, g, wall_x = points[i], np.asarray(lays.goal[i], np.float64), float(lays.gap[i, 0])
        direct = np.linalg.norm(g - p)
        if not (bool(lays.has_gap[i]) and (p[0] - wall_x) * (g[0] - wall_x) < 0):
            assert got[i] == pytest.approx(direct, rel=1e-5, abs=1e-5)
            continue
        best = np.inf
        for w in range(3):
            if not bool(valid[i, w]):
                continue
            a, b = max(float(lo[i, w]), -50.0), min(float(hi[i, w]), 50.0)
            ys = np.linspace(a, b, 20001)
            c = np.stack([np.full_like(ys, wall_x), ys], axis=-1)
            best = min(best, np.min(np.linalg.norm(c - p, axis=-1) + np.linalg.norm(g - c, axis=-1)))
        assert best >= direct - 1e-6
        assert got[i] == pytest.approx(best, abs=2e-3), (name, i, seed)


def test_path_distance_is_continuous_through_the_gap():
    """Crossing the wall inside the gap changes the path length smoothly (a potential)."""
    lay = arena.scenario("6x6")  # gap y in [0.5, 2.0] at x = 1
    xs = jnp.linspace(0.5, 1.5, 201)
    d = jax.vmap(lambda x: arena.path_distance(lay, jnp.stack([x, 1.25]), 0.35))(xs)
    assert float(jnp.max(jnp.abs(jnp.diff(d)))) < 0.006
    # Below the gap the path bends round its lower end (y = 0.5 + 0.35).
    p = jnp.array([0.0, -2.0])
    corner = jnp.array([1.0, 0.85])
    expect = jnp.linalg.norm(corner - p) + jnp.linalg.norm(lay.goal - corner)
    assert float(arena.path_distance(lay, p, 0.35)) == pytest.approx(float(expect), rel=1e-5)


ROOMS = ("rooms-6", "rooms-9", "rooms-12", "rooms-6-12")


def _free_cells(lays, half, h=0.05, margin=0.05):
    """(free (B, n, n), cell(p)): the cells of a grid of side h over [-half, half]^2 where the
    footprint plus `margin` touches nothing and stays in bounds, and a point's cell indices."""
    xs = np.arange(-half + h / 2, half, h, dtype=np.float32)
    pts = jnp.asarray(np.stack(np.meshgrid(xs, xs, indexing="ij"), -1).reshape(-1, 2))

    @jax.jit
    def clearance(lay):
        d = jax.vmap(lambda p: arena.distance_to_obstacles(lay, p))(pts)
        return jnp.where(jax.vmap(lambda p: arena.in_bounds(lay, p))(pts), d, -1.0)

    free = np.asarray(jax.vmap(clearance)(lays)).reshape(-1, len(xs), len(xs))
    cell = lambda p: np.clip(np.round((np.asarray(p) + half - h / 2) / h).astype(int), 0, len(xs) - 1)  # noqa: E731
    return free >= CFG.vehicle_radius_m + margin, cell


@pytest.mark.parametrize("name", ROOMS)
def test_test_rooms(name, seed):
    """2,000 fresh draws of each test room: sides in the room's range, a 1.5 m gap, no
    cylinders, start and goal clear and on either side of the wall, nothing non-finite."""
    from mjxnav.scenarios import ROOM_SIDE_RANGES_M

    lays = _batch(name, 2000, seed)
    assert all(np.isfinite(np.asarray(x, float)).all() for x in jax.tree_util.tree_leaves(lays))
    size = np.asarray(lays.bounds[:, 1] - lays.bounds[:, 0])
    lo, hi = ROOM_SIDE_RANGES_M[name]
    assert np.all(size >= lo - 1e-4) and np.all(size <= hi + 1e-4)
    assert size.min() < lo + 0.1 and size.max() > hi - 0.1, "sides should fill the range"
    np.testing.assert_allclose(lays.gap[:, 2] - lays.gap[:, 1], arena.ROOMS_GAP_WIDTH_M, atol=1e-5)
    assert not np.asarray(lays.cyl_valid).any()
    dist = jax.vmap(arena.distance_to_obstacles)
    margin = CFG.vehicle_radius_m + CFG.clearance_m - 1e-4
    assert np.all(dist(lays, lays.start) >= margin) and np.all(dist(lays, lays.goal) >= margin)
    assert np.all(jax.vmap(arena.in_bounds)(lays, lays.start))
    assert np.all(jax.vmap(arena.in_bounds)(lays, lays.goal))
    assert np.all(lays.start[:, 0] < lays.gap[:, 0]) and np.all(lays.goal[:, 0] > lays.gap[:, 0])
    # The gap is inside the wall's span, so the opening is the full 1.5 m.
    assert np.all(lays.gap[:, 1] >= lays.bounds[:, 0, 1] - 1e-5)
    assert np.all(lays.gap[:, 2] <= lays.bounds[:, 1, 1] + 1e-5)
    sub = jax.tree.map(lambda x: x[:32], lays)
    free, cell = _free_cells(sub, hi / 2)
    start, goal = cell(sub.start), cell(sub.goal)
    assert _reachable(free, start, goal).all(), "the gap should let the vehicle through"


def test_rooms_6_12_is_random_without_cylinders(seed):
    """rooms-6-12 draws random's enclosure, interior wall, start and goal from the same key;
    only the gap's width (hence its place) and the cylinders differ."""
    plain, rooms = _batch("random", 256, seed), _batch("rooms-6-12", 256, seed)
    for field in ("bounds", "start", "goal"):
        np.testing.assert_array_equal(getattr(plain, field), getattr(rooms, field), err_msg=field)
    np.testing.assert_array_equal(plain.gap[:, 0], rooms.gap[:, 0])


def test_table3_unseen(seed):
    """2,000 draws of table3-unseen: each of env1u..env4u, start and goal jittered yet clear of
    every obstacle, obstacles training never shows (free-standing boxes, radii other than
    0.3 m), and on a 5 cm grid a path from start to goal for the footprint plus 5 cm."""
    lays = _batch("table3-unseen", 2000, seed)
    assert all(np.isfinite(np.asarray(x, float)).all() for x in jax.tree_util.tree_leaves(lays))
    fixed = {n: arena.scenario(n) for n in arena.TABLE3_UNSEEN}
    drawn = {n: np.all(np.isclose(np.asarray(lays.wall_center), np.asarray(f.wall_center)), axis=(1, 2))
             for n, f in fixed.items()}
    counts = [int(d.sum()) for d in drawn.values()]
    assert sum(counts) == 2000 and min(counts) > 400, counts
    dist = jax.vmap(arena.distance_to_obstacles)
    margin = CFG.vehicle_radius_m + CFG.clearance_m - 1e-4
    assert np.all(dist(lays, lays.start) >= margin) and np.all(dist(lays, lays.goal) >= margin)
    assert np.all(jax.vmap(arena.in_bounds)(lays, lays.start))
    jitter = np.abs(np.asarray(lays.start) - np.stack([np.asarray(fixed[n].start) for n in fixed])[
        np.argmax(np.stack(list(drawn.values())), axis=0)])
    assert jitter.max() <= arena.TABLE3_UNSEEN_JITTER_M + 1e-5 and jitter.max() > 0.1
    for name, lay in fixed.items():
        radii = np.asarray(lay.cyl_radius)[np.asarray(lay.cyl_valid)]
        assert len(radii) and not np.any(np.isclose(radii, CFG.cylinder_radius_m)), name
        assert np.asarray(lay.wall_valid)[6:].any(), f"{name} should hold a free-standing box"
        assert float(arena.distance_to_obstacles(lay, lay.start)) >= margin + 0.15 * np.sqrt(2) - 1e-4
        assert float(arena.distance_to_obstacles(lay, lay.goal)) >= margin + 0.15 * np.sqrt(2) - 1e-4
    sub = jax.tree.map(lambda x: x[:64], lays)
    free, cell = _free_cells(sub, arena.TABLE3_ROOM_M / 2, margin=0.05)
    assert _reachable(free, cell(sub.start), cell(sub.goal)).all()
    with pytest.raises(ValueError, match="max_walls >= 8"):
        arena.scenario("table3-unseen", jax.random.PRNGKey(0), ArenaConfig(max_walls=6))


def test_study_scenarios_fly_in_the_env(seed):
    """The test rooms and the unseen Table 3 reset and step in a jitted, vmapped NavEnv with
    finite observations (the LiDAR and the collision check read the turned boxes)."""
    from mjxnav.config import EnvConfig
    from mjxnav.task.env import NavEnv

    env = NavEnv(EnvConfig(scenario="rooms-12:1,table3-unseen:1", backend="rigid", episode_steps=5))
    keys = jax.random.split(jax.random.PRNGKey(seed), 64)
    state = jax.jit(jax.vmap(env.reset))(keys)
    step = jax.jit(jax.vmap(env.step))
    for _ in range(3):
        state = step(state, jnp.zeros((64, 2)))
    assert np.all(np.isfinite(np.asarray(state.obs)))
    assert not np.asarray(state.done).any()
