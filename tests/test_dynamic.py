"""Issue 39's `dynamic` level: the generator's guarantees, the obstacle motion (JAX, its NumPy
twin, inside NavEnv's jitted step, MJX / rigid / C MuJoCo mocap bodies), the LiDAR against
mj_ray on moved cylinders, static scenarios unchanged, failure classes and the baselines."""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjxnav import scenarios
from mjxnav.config import ArenaConfig, EnvConfig, preset
from mjxnav.deploy.sim2sim import Lidar, SceneObstacles
from mjxnav.evaluation import (
    FAILURE_CLASSES,
    Rollout,
    classify,
    planners_dynamic,
    run_trials,
)
from mjxnav.sim import arena, lidar, motion
from mjxnav.sim.layout import distance_to_obstacles
from mjxnav.task.env import NavEnv

CFG = ArenaConfig(max_cylinders=12)
DT, WALL_T = 0.02, CFG.wall_thickness_m


def _layouts(n, seed=0):
    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    return jax.vmap(lambda k: arena.scenario("dynamic", k, CFG))(keys)


def _one(layouts, i):
    return jax.tree_util.tree_map(lambda a: np.asarray(a[i]), layouts)


def test_dynamic_builds_jits_and_keeps_its_guarantees(fresh_seed):
    n, steps = 200, int(CFG.dynamic_start_clear_s / DT)
    lay = _layouts(n, fresh_seed)
    valid = np.asarray(lay.cyl_valid)
    count = valid.sum(-1)
    assert count.min() >= 1 and count.max() <= 12 and np.mean(count >= 4) > 0.9
    speed = np.linalg.norm(np.asarray(lay.cyl_velocity), axis=-1)
    lo, hi = CFG.dynamic_speed_range_mps
    assert np.all((speed[valid] >= lo - 1e-6) & (speed[valid] <= hi + 1e-6))
    assert np.all(speed[~valid] == 0)
    # At t = 0 nothing overlaps the start or the goal (with clearance); for the first second
    # no cylinder reaches the start footprint.
    rv, clear = CFG.vehicle_radius_m, CFG.clearance_m
    advance = jax.jit(jax.vmap(lambda la: motion.advance(la, DT, WALL_T)))
    cur = lay
    for t in range(steps + 1):
        c, r = np.asarray(cur.cyl_center), np.asarray(cur.cyl_radius)
        d_start = np.linalg.norm(c - np.asarray(lay.start)[:, None], axis=-1) - r - rv
        assert np.all(d_start[valid] >= (clear if t == 0 else 0.0) - 1e-4), t
        if t == 0:
            d_goal = np.linalg.norm(c - np.asarray(lay.goal)[:, None], axis=-1) - r - rv
            assert np.all(d_goal[valid] >= clear - 1e-4)
        cur = advance(cur)


def test_motion_bounces_inside_its_side_keeps_speed_and_the_numpy_twin_agrees(fresh_seed):
    lay = _layouts(8, fresh_seed)
    step = jax.jit(jax.vmap(lambda la: motion.advance(la, DT, WALL_T)))
    twin = [_one(lay, i) for i in range(8)]
    cur = lay
    side0 = np.sign(np.asarray(lay.cyl_center)[..., 0] - np.asarray(lay.gap)[:, None, 0])
    speed0 = np.linalg.norm(np.asarray(lay.cyl_velocity), axis=-1)
    for _ in range(500):
        cur = step(cur)
        twin = [motion.advance(t, DT, WALL_T, np) for t in twin]
    c = np.asarray(cur.cyl_center)
    # Float32 rounding, amplified at contacts: the twin is for figures (sim2sim uses the JAX
    # function's own trajectory, `Moving.trajectory`).
    np.testing.assert_allclose(np.stack([t.cyl_center for t in twin]), c, atol=2e-4)
    v = np.asarray(cur.cyl_valid)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(cur.cyl_velocity), axis=-1), speed0,
                               atol=1e-5)
    side = np.sign(c[..., 0] - np.asarray(lay.gap)[:, None, 0])
    assert np.all(side[v] == side0[v])
    r = np.asarray(cur.cyl_radius)[..., None]
    bounds = np.asarray(lay.bounds)
    assert np.all((c >= bounds[:, None, 0] + r - 0.05)[v]) and np.all((c <= bounds[:, None, 1] - r + 0.05)[v])
    assert np.abs(c - np.asarray(lay.cyl_center))[v].max() > 0.5  # they did move


def test_a_static_layout_passes_the_motion_unchanged_bit_for_bit():
    lay = arena.scenario("random", jax.random.PRNGKey(1), CFG)
    moved = motion.advance(lay, DT, WALL_T)
    for a, b in zip(jax.tree_util.tree_leaves(lay), jax.tree_util.tree_leaves(moved)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_static_scenarios_run_the_static_program_and_moving_ones_the_motion():
    static = NavEnv(EnvConfig(scenario="6x6", backend="rigid"))
    mixed = NavEnv(EnvConfig(scenario="random:1,dynamic:1", backend="rigid", arena=CFG))
    assert isinstance(static.motion, motion.Static) and isinstance(mixed.motion, motion.Moving)
    assert isinstance(NavEnv(EnvConfig(scenario="levels", arena=CFG)).motion, motion.Moving)
    key, action = jax.random.PRNGKey(0), jnp.zeros(2)
    program = lambda e: str(jax.make_jaxpr(lambda k, a: e.step(e.reset(k), a))(key, action))
    assert "_obstacle_motion" not in program(static) and "_obstacle_motion" in program(mixed)


@pytest.mark.slow
def test_a_static_scenario_flies_alike_with_and_without_the_motion_stage():
    """Zero velocities: the Moving stage changes nothing (the velocities-zero guarantee)."""
    cfg = EnvConfig(scenario="random", backend="rigid", episode_steps=40)
    envs = [NavEnv(cfg), NavEnv(cfg, moving=True)]
    out = []
    for env in envs:
        step = jax.jit(jax.vmap(env.step))
        state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(3), 4))
        obs = []
        for t in range(60):
            state = step(state, jnp.full((4, 2), 0.6) * jnp.array([1.0, np.sin(t / 7)]))
            obs.append(np.asarray(state.obs))
        out.append(np.stack(obs))
    np.testing.assert_array_equal(out[0], out[1])


def test_the_motion_runs_inside_the_jitted_step_without_recompiling():
    env = NavEnv(EnvConfig(scenario="dynamic", backend="rigid", arena=CFG))
    step = jax.jit(jax.vmap(env.step))
    state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 3))
    first = np.asarray(state.info["nav"].layout.cyl_center)
    for _ in range(5):
        state = step(state, jnp.zeros((3, 2)))
    assert step._cache_size() == 1
    moved = np.asarray(state.info["nav"].layout.cyl_center)
    alive = np.asarray(state.info["nav"].step) == 5
    assert alive.any() and np.abs(moved - first)[alive].max() > 0.01


def _safe_layout(seed):
    """A dynamic layout whose cylinders all move on the goal's side of the interior wall, so a
    vehicle hovering at the start lives 500 steps."""
    lay = _one(_layouts(1, seed), 0)
    wall_x = float(lay.gap[0])
    right = lay.cyl_center[:, 0] > wall_x
    return jax.tree_util.tree_map(jnp.asarray, dataclasses.replace(
        lay, cyl_valid=lay.cyl_valid & right,
        cyl_velocity=np.where((lay.cyl_valid & right)[:, None], lay.cyl_velocity, 0.0)))


def _mocap_scene(layout):
    model = mujoco.MjModel.from_xml_string(arena.to_mjcf(jax.tree_util.tree_map(np.asarray, layout), CFG))
    return model, mujoco.MjData(model), motion.mocap_ids(model, CFG.max_cylinders)


@pytest.mark.parametrize("backend", ["rigid", pytest.param("mjx", marks=pytest.mark.slow)])
def test_obstacles_agree_between_the_backends_and_c_mujoco_over_500_steps(backend):
    layout = _safe_layout(5)
    assert bool(np.any(np.asarray(layout.cyl_valid)))
    cfg = EnvConfig(scenario="dynamic", backend=backend, arena=CFG, episode_steps=600)
    env = NavEnv(cfg)
    steps = 500

    def fly(state, _):
        state = env.step(state, jnp.zeros(2))
        model = env.physics_model(state.info["nav"].layout)
        geom = (model.geom_pos[env.geom_ids[CFG.max_walls:], :2] if model is not None
                else state.info["nav"].layout.cyl_center)
        return state, (state.info["nav"].layout.cyl_center, geom, state.done)

    _, (centers, geoms, done) = jax.jit(lambda s: jax.lax.scan(fly, s, None, steps))(
        env.reset_to(layout, jax.random.PRNGKey(0)))
    assert not np.any(np.asarray(done))
    np.testing.assert_array_equal(np.asarray(geoms), np.asarray(centers))  # MJX's geoms follow
    model, data, ids = _mocap_scene(layout)
    cyl = arena.obstacle_geom_ids(model, CFG)[CFG.max_walls:]
    # What the C MuJoCo loop (sim2sim.fly) writes into the mocap bodies.
    batch = jax.tree_util.tree_map(lambda a: a[None], layout)
    paths = motion.stage(cfg, True).trajectory(batch, steps)[:, 0]
    twin = jax.tree_util.tree_map(np.asarray, layout)
    valid = np.asarray(layout.cyl_valid)
    for t in range(steps):
        motion.write_mocap(data, ids, twin.replace(cyl_center=paths[t]))
        mujoco.mj_kinematics(model, data)
        np.testing.assert_allclose(data.geom_xpos[cyl, :2][valid], np.asarray(centers[t])[valid],
                                   atol=1e-5)


def test_lidar_sees_a_moving_cylinder_where_mj_ray_does(fresh_seed):
    layout = _one(_layouts(1, fresh_seed), 0)
    model, data, ids = _mocap_scene(layout)
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, arena.VEHICLE_BODY)
    sensor = Lidar(EnvConfig().lidar, body)
    rng = np.random.default_rng(fresh_seed)
    cur = layout
    for t in range(60):
        cur = motion.advance(cur, DT, WALL_T, np)
        if t % 20 != 19:
            continue
        motion.write_mocap(data, ids, cur)
        mujoco.mj_kinematics(model, data)
        lo, hi = np.asarray(cur.bounds)
        # A LiDAR centre inside an obstacle is not a state the vehicle can be in, and there the
        # two ray casts disagree by design (an exit point against none): keep 0.3 m clear.
        xy = rng.uniform(lo + 0.3, hi - 0.3)
        while float(distance_to_obstacles(jax.tree_util.tree_map(jnp.asarray, cur),
                                          jnp.asarray(xy))) < 0.3:
            xy = rng.uniform(lo + 0.3, hi - 0.3)
        yaw = rng.uniform(-np.pi, np.pi)
        ours = np.asarray(lidar.scan(jax.tree_util.tree_map(jnp.asarray, cur), jnp.asarray(xy), yaw))
        err = np.abs(ours - sensor.scan(model, data, np.array([*xy, 1.0]), yaw))
        # A beam grazing a rim within float32 rounding may hit in one and miss in the other
        # (as in tests/test_lidar.py): it must agree turned by 1e-6 rad.
        grazing = np.flatnonzero(err >= 1e-4)
        if 0 < grazing.size <= 2:
            near = np.min([np.abs(ours - sensor.scan(model, data, np.array([*xy, 1.0]), yaw + s))
                           for s in (-1e-6, 1e-6)], axis=0)
            err[grazing] = near[grazing]
        assert err.max() < 1e-4, (xy, yaw, int(err.argmax()))
        # The scene's collision geometry reads the moved cylinders too.
        c = SceneObstacles.of(model, data).clearance(np.array([*xy, 1.0]))
        np.testing.assert_allclose(c, float(arena.distance_to_obstacles(
            jax.tree_util.tree_map(jnp.asarray, cur), jnp.asarray(xy))), atol=1e-4)


def test_a_moving_collision_is_classified_head_on_side_or_rear():
    """One moving cylinder at (1, 0); the vehicle ends touching it from three directions,
    travelling +x: head-on (cylinder ahead), side (beside), rear (behind)."""
    base = arena.scenario("6x6", None, CFG)
    cyl = base.replace(
        cyl_center=base.cyl_center.at[0].set(jnp.array([-1.0, -1.5])),
        cyl_radius=base.cyl_radius.at[0].set(0.3), cyl_valid=base.cyl_valid.at[0].set(True),
        cyl_velocity=base.cyl_velocity.at[0].set(jnp.array([0.5, 0.0])))
    end_center = np.array([-1.0, -1.5]) + 0.5 * DT * np.arange(1, 4)[:, None] * [1, 0]
    # The trial ends on step 3, touching the cylinder's place then.
    offsets = {"head_on": [-0.5, 0.0], "side": [0.0, 0.5], "rear": [0.5, 0.0]}
    t_steps, n = 5, len(offsets)
    position = np.zeros((t_steps, n, 3))
    position[..., 2] = 1.0
    for i, off in enumerate(offsets.values()):
        position[:, i, :2] = end_center[-1] + off
    velocity = np.zeros((t_steps, n, 3))
    velocity[..., 0] = 1.0
    alive = np.zeros((t_steps, n), bool)
    alive[:3] = True
    layouts = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (n, *a.shape)), cyl)
    ones, zeros = np.ones(n, np.float32), np.zeros(n, np.float32)
    rollout = Rollout(layouts=layouts, position=position, velocity=velocity, alive=alive,
                      ranges=np.zeros((t_steps, 417)), yaw=np.zeros((t_steps, n)),
                      outcome={"success": zeros, "collision": ones, "reached": zeros})
    classes, _ = classify(rollout, EnvConfig(arena=CFG))
    assert [FAILURE_CLASSES[c] for c in np.asarray(classes)] == [
        f"collision_moving_{k}" for k in offsets]


def test_dynamic_baselines_fly_the_harness_and_exist_on_the_command_line():
    cfg = EnvConfig(backend="rigid", episode_steps=30, arena=CFG)
    env = NavEnv(cfg)
    layouts = _layouts(3)
    for name in ("lidar-dynamic", "privileged-dynamic"):
        planner = planners_dynamic.make(name, cfg)
        rollout = run_trials(planner, env, layouts)
        assert np.asarray(rollout.outcome["length"]).min() > 0
        assert np.all(np.isfinite(np.asarray(rollout.position)))
    with pytest.raises(ValueError, match="planner must be one of"):
        planners_dynamic.make("nope")


@pytest.mark.slow
def test_the_oracle_predicts_the_cylinders_where_navenv_moves_them(fresh_seed):
    """The oracle's futures of a fresh dynamic layout are the cylinders' centers that NavEnv's
    own steps produce, sample by sample (the same motion, period and wall thickness)."""
    cfg = EnvConfig(backend="rigid", scenario="dynamic", arena=CFG)
    env = NavEnv(cfg)
    oracle = planners_dynamic.make("oracle-dynamic", cfg, horizon_steps=12, sample_every=3)
    state = jax.jit(env.reset)(jax.random.PRNGKey(fresh_seed))
    layout = state.info["nav"].layout
    predicted = np.asarray(jax.jit(oracle.futures)(layout))
    step = jax.jit(env.step)
    moved = []
    for i in range(12):
        state = step(state, jnp.zeros(2))
        assert not bool(state.done), f"seed {fresh_seed}: the episode ended at step {i + 1}"
        moved.append(np.asarray(state.info["nav"].layout.cyl_center))
    np.testing.assert_allclose(predicted, np.stack(moved)[2::3], atol=1e-5)


@pytest.mark.slow
def test_the_oracle_dodges_a_cylinder_that_hits_a_hovering_vehicle():
    """A cylinder 1.6 m ahead of the start, coming at 1.2 m/s: hovering is hit within a
    second; the oracle gets out of its way and does not collide."""
    cfg = EnvConfig(backend="rigid", scenario="dynamic", episode_steps=150, arena=CFG)
    env = NavEnv(cfg)
    base = arena.scenario("6x6", None, CFG)
    start = np.asarray(base.start)
    layout = base.replace(
        cyl_center=base.cyl_center.at[0].set(jnp.asarray(start + [1.6, 0.0], jnp.float32)),
        cyl_radius=base.cyl_radius.at[0].set(0.3), cyl_valid=base.cyl_valid.at[0].set(True),
        cyl_velocity=base.cyl_velocity.at[0].set(jnp.array([-1.2, 0.0])))
    layouts = jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], layout)
    hover = run_trials(_Hover(), env, layouts)
    assert np.asarray(hover.outcome["collision"])[0] > 0
    assert np.asarray(hover.outcome["length"])[0] < 60
    oracle = run_trials(planners_dynamic.make("oracle-dynamic", cfg), env, layouts)
    assert np.asarray(oracle.outcome["collision"])[0] == 0


def test_the_levels_preset_trains_on_the_mix_with_a_scan_memory():
    cfg = preset("gpu-levels")
    assert cfg.env.scenario == scenarios.LEVELS_MIX and cfg.eval_scenario == "random"
    assert cfg.env.scan_memory_frames == 2 and cfg.env.arena.max_cylinders >= 12
    assert cfg.env.curriculum.replay_prob == 0.0 and cfg.env.layout_draw == "rollout"
    env = NavEnv(cfg.env)
    assert env.motion.moving
    state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    assert state.obs.shape == (env.observation_size,)


@dataclasses.dataclass(frozen=True)
class _Hover:
    """An Actor that always commands zero velocity."""

    def init(self, params, layouts, obs):
        return ()

    def act(self, params, carry, obs, info, key):
        return jnp.zeros((obs.shape[0], 2)), carry


@pytest.mark.slow
def test_c_mujoco_flights_meet_the_moving_cylinders_when_navenv_does():
    """Hovering at the start of 8 dynamic layouts: the moving cylinders hit the vehicle on the
    same steps in NavEnv (rigid) and in sim2sim.fly (C MuJoCo, mocap bodies)."""
    from mjxnav.deploy import sim2sim
    from mjxnav.evaluation import scenario_layouts

    cfg = EnvConfig(scenario="dynamic", backend="rigid", arena=CFG)
    layouts = scenario_layouts("dynamic", 8, 1, CFG)
    rollout = run_trials(_Hover(), NavEnv(cfg), layouts)
    flights = sim2sim.fly(lambda obs: np.zeros((obs.shape[0], 2), np.float32), layouts, cfg)
    np.testing.assert_array_equal(np.asarray(rollout.outcome["collision"]) > 0, flights.collision)
    np.testing.assert_array_equal(np.asarray(rollout.outcome["length"]), flights.length)
    assert flights.collision.any()
    hit = [FAILURE_CLASSES[c] for c in np.asarray(rollout.outcome["failure_class"]) if c >= 0
           and FAILURE_CLASSES[c].startswith("collision")]
    assert hit and all(c.startswith("collision_moving_") for c in hit)
