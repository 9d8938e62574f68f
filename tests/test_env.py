"""NavEnv: shapes, bounds, auto-reset, scripted reward and termination cases, brax tooling."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers.training import EpisodeWrapper, VmapWrapper
from brax.training import acting

from mjxnav.sim import arena
from mjxnav.sim import lidar
from mjxnav.learn.checkpoint import load_policy
from mjxnav.config import EnvConfig, RandomizationConfig, RewardConfig
from mjxnav.task.env import EPISODE_METRICS, NavEnv
from mjxnav.evaluation.trials import run_trials, scenario_layouts


@functools.lru_cache(maxsize=None)
def make_env(**kwargs):
    return NavEnv(EnvConfig(**kwargs))


@functools.lru_cache(maxsize=None)
def rollout_fn(env):
    """Jitted (states, actions [T, B, 2]) -> (final states, per-step states)."""

    def run(states, actions):
        def body(s, a):
            s = jax.vmap(env.step)(s, a)
            return s, s

        return jax.lax.scan(body, states, actions)

    return jax.jit(run)


def batch_reset_to(env, layouts, seed=0):
    keys = jax.random.split(jax.random.PRNGKey(seed), len(layouts))
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *layouts)
    return jax.jit(jax.vmap(env.reset_to))(stacked, keys)


def with_start(layout, start, goal=None):
    goal = layout.goal if goal is None else jnp.asarray(goal, jnp.float32)
    return layout.replace(start=jnp.asarray(start, jnp.float32), goal=goal)


@pytest.mark.slow
def test_shapes_bounds_and_no_nan_over_1000_steps():
    env = make_env(scenario="random", backend="rigid")
    assert env.observation_size == 423 and env.action_size == 2
    n, steps = 64, 1000
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), n))
    assert states.obs.shape == (n, 423)
    actions = jax.random.uniform(jax.random.PRNGKey(1), (steps, n, 2), minval=-1.5, maxval=1.5)
    actions = actions.at[::97, ::5].set(jnp.nan)  # bad commands must be harmless
    final, traj = rollout_fn(env)(states, actions)
    obs = np.asarray(traj.obs)
    assert np.isfinite(obs).all() and obs.min() >= -1.0 and obs.max() <= 1.0
    for leaf in jax.tree_util.tree_leaves((traj.reward, traj.metrics, final.info, final.pipeline_state)):
        assert np.isfinite(np.asarray(leaf, float)).all()
    assert float(traj.done.sum()) > 0, "random flight should end some episodes"
    assert set(traj.metrics) >= {f"episode/{m}" for m in EPISODE_METRICS} | {"episode/done"}


@pytest.mark.slow
def test_mjx_backend_steps_and_matches_rigid():
    n, steps = 8, 25
    actions = jax.random.uniform(jax.random.PRNGKey(2), (steps, n, 2), minval=-1, maxval=1)
    obs = {}
    for backend in ("mjx", "rigid"):
        env = make_env(scenario="6x6", backend=backend)
        states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), n))
        _, traj = rollout_fn(env)(states, actions)
        obs[backend] = np.asarray(traj.obs)
    assert np.isfinite(obs["mjx"]).all()
    np.testing.assert_allclose(obs["mjx"], obs["rigid"], atol=2e-3)


@pytest.mark.slow
def test_auto_reset_draws_new_layouts():
    env = make_env(scenario="random", backend="rigid", episode_steps=3)
    n = 16
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(3), n))
    final, traj = rollout_fn(env)(states, jnp.zeros((3, n, 2)))
    assert np.all(traj.done[-1] == 1.0) and np.all(traj.info["truncation"][-1] == 1.0)
    before, after = states.info["nav"].layout, final.info["nav"].layout
    assert np.all(np.any(np.abs(before.bounds - after.bounds) > 1e-3, axis=(1, 2)))
    assert np.all(np.linalg.norm(before.start - after.start, axis=-1) > 1e-3)
    # The observation after the reset is the new episode's first one, at the new start.
    goal_obs = (after.goal - after.start) / env.config.goal_scale_m
    np.testing.assert_allclose(final.obs[:, :2], np.clip(goal_obs, -1, 1), atol=1e-3)
    assert np.all(final.info["nav"].step == 0) and np.all(final.obs[:, -2:] == 0)


@pytest.mark.slow
def test_observation_layout():
    env = make_env(scenario="6x6", backend="rigid")
    lay = arena.scenario("9x9", jax.random.PRNGKey(5))
    state = batch_reset_to(env, [lay])
    obs = np.asarray(state.obs[0])
    np.testing.assert_allclose(obs[:2], np.clip((lay.goal - lay.start) / 15.0, -1, 1), atol=1e-5)
    np.testing.assert_allclose(obs[2:4], 0.0, atol=1e-5)
    ranges = lidar.scan(lay, lay.start, lay.start_yaw)
    np.testing.assert_allclose(obs[4:421], 2 * np.asarray(ranges) / 5.0 - 1, atol=1e-5)
    final, _ = rollout_fn(env)(state, jnp.full((1, 1, 2), 0.5))
    np.testing.assert_allclose(final.obs[0, -2:], [0.5, 0.5])
    assert final.obs[0, 2] > 0 and final.obs[0, 3] > 0  # it started moving toward +x, +y


@pytest.mark.slow
def test_scripted_goal_collision_and_timeout():
    """Three flights in one batch: into the goal, into a wall, and holding until the limit."""
    env = make_env(scenario="6x6", backend="rigid", episode_steps=120)
    base = arena.scenario("6x6")  # interior wall x in [0.9, 1.1], opening y in [0.5, 2.0]
    goal_run = with_start(base, [-2.2, -1.5], goal=[-0.6, -1.5])
    wall_run = with_start(base, [0.5, -1.0])
    hold = with_start(base, [-2.0, -2.0])
    states = batch_reset_to(env, [goal_run, wall_run, hold])
    actions = np.zeros((120, 3, 2), np.float32)
    actions[:, 0, 0] = np.where(np.arange(120) < 30, 0.5, 0.0)  # 1.5 m/s toward the goal, then stop
    actions[:, 1, 0] = 1.0  # full speed into the interior wall
    _, traj = rollout_fn(env)(states, jnp.asarray(actions))
    m = {k: np.asarray(v) for k, v in traj.metrics.items()}
    done, trunc, reward = np.asarray(traj.done), np.asarray(traj.info["truncation"]), np.asarray(traj.reward)

    # Goal flight: k_goal exactly once (first entry), approach reward before, success at the end.
    assert m["reward/goal"][:, 0].sum() == pytest.approx(10.0)
    entry = int(np.argmax(m["reward/goal"][:, 0] > 0))
    assert np.all(m["reward/dis"][:entry, 0] >= 0) and m["reward/dis"][:entry, 0].sum() > 1.0
    assert done[:, 0].sum() == 1 and done[-1, 0] == 1 and trunc[-1, 0] == 1
    assert m["episode/success"][-1, 0] == 1 and m["reward/ng"][-1, 0] == 0
    assert m["episode/time_to_goal_s"][-1, 0] == pytest.approx((entry + 1) * 0.02)

    # Wall flight: a collision terminates (no truncation) with k_obs.
    hit = int(np.argmax(done[:, 1]))
    assert 0 < hit < 40 and trunc[hit, 1] == 0
    assert m["reward/ng"][hit, 1] == -5.0 and m["episode/collision"][hit, 1] == 1
    assert m["episode/min_clearance_m"][hit, 1] < 0
    assert reward[hit, 1] == pytest.approx(sum(m[f"reward/{t}"][hit, 1] for t in ("dis", "v", "a", "goal", "ng")))
    np.testing.assert_array_equal(m["reward/clear"], 0.0)  # k_clear = 0 by default: Eq. 2 as printed

    # Holding: truncated at the limit without reaching: k_step, a timeout, bootstrap obs kept.
    assert done[:, 2].sum() == 1 and done[-1, 2] == 1 and trunc[-1, 2] == 1
    assert m["reward/ng"][-1, 2] == -3.0 and m["episode/timeout"][-1, 2] == 1
    final_obs = np.asarray(traj.info["final_obs"][-1, 2])
    assert np.allclose(final_obs[:2], (np.asarray(hold.goal) - [-2.0, -2.0]) / 15.0, atol=2e-3)
    assert not np.allclose(final_obs, traj.obs[-1, 2])  # obs is the next episode's
    for k in ("episode/success", "episode/collision", "episode/timeout"):
        assert set(np.unique(m[k])) <= {0.0, 1.0}
    outcome = m["episode/success"] + m["episode/collision"] + m["episode/timeout"]
    np.testing.assert_array_equal(outcome[done == 1], 1.0)


@pytest.mark.slow
def test_clearance_term_along_a_flight_into_the_wall(fresh_seed):
    """With k_clear on, reward/clear of every step equals the formula applied to the footprint's
    clearance at the step's end position, computed here from the layout by hand (distance to the
    interior wall's face minus the vehicle radius), and it is part of the reward."""
    rng = np.random.default_rng(fresh_seed)
    k, margin = -float(rng.uniform(0.05, 0.5)), float(rng.uniform(0.2, 0.8))
    env = make_env(scenario="6x6", backend="rigid", episode_steps=120,
                   reward=RewardConfig(k_clear=k, clear_margin_m=margin))
    y0 = float(rng.uniform(-1.5, -0.5))  # below the opening (y in [0.5, 2.0]), > 1 m from the enclosure
    states = batch_reset_to(env, [with_start(arena.scenario("6x6"), [-1.0, y0])])
    speed = float(rng.uniform(0.4, 1.0))  # 1.2-3 m/s commanded
    _, traj = rollout_fn(env)(states, jnp.tile(jnp.array([speed, 0.0], jnp.float32), (100, 1, 1)))
    done = np.asarray(traj.done[:, 0])
    hit = int(np.argmax(done))
    assert done[hit] and np.asarray(traj.metrics["episode/collision"])[hit, 0] == 1
    x = np.asarray(traj.info["nav"].final_position)[: hit + 1, 0, 0]
    clearance = (0.9 - x) - 0.25  # the interior wall's face at x = 0.9, the footprint's radius
    expected = k * np.clip(1 - clearance / margin, 0, 1)
    got = np.asarray(traj.metrics["reward/clear"])[: hit + 1, 0]
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-5)
    assert got[0] == 0.0 and got[hit] == pytest.approx(k)
    terms = sum(np.asarray(traj.metrics[f"reward/{t}"])[hit, 0] for t in ("dis", "v", "a", "goal", "ng", "clear"))
    assert np.asarray(traj.reward)[hit, 0] == pytest.approx(terms)


def test_clearance_look_ahead_along_a_flight_into_the_wall(fresh_seed):
    """With clear_lookahead_s on, reward/clear of every step reads the smaller of the footprint's
    clearance at the step's end and at the end position plus velocity * look-ahead, both by hand
    from the interior wall's slab (x in [0.9, 1.1] below the opening): it charges earlier than
    without the look-ahead, and the same at contact."""
    rng = np.random.default_rng(fresh_seed)
    k, margin = -float(rng.uniform(0.05, 0.5)), float(rng.uniform(0.2, 0.5))
    tau = float(rng.uniform(0.1, 0.5))
    env = make_env(scenario="6x6", backend="rigid", episode_steps=120,
                   reward=RewardConfig(k_clear=k, clear_margin_m=margin, clear_lookahead_s=tau))
    y0 = float(rng.uniform(-1.5, -0.5))
    states = batch_reset_to(env, [with_start(arena.scenario("6x6"), [-1.0, y0])])
    speed = float(rng.uniform(0.4, 1.0))
    _, traj = rollout_fn(env)(states, jnp.tile(jnp.array([speed, 0.0], jnp.float32), (100, 1, 1)))
    done = np.asarray(traj.done[:, 0])
    hit = int(np.argmax(done))
    assert done[hit] and np.asarray(traj.metrics["episode/collision"])[hit, 0] == 1
    pos = np.asarray(traj.info["nav"].final_position)[: hit + 1, 0, :2]
    vel = np.asarray(traj.info["nav"].final_velocity)[: hit + 1, 0, :2]

    def slab(x):  # signed distance to the wall slab x in [0.9, 1.1], minus the footprint
        return np.where(x < 0.9, 0.9 - x, np.where(x > 1.1, x - 1.1,
                                                   -np.minimum(x - 0.9, 1.1 - x))) - 0.25

    ahead = pos + vel * tau
    assert np.all(np.abs(ahead[:, 1] - y0) < 0.4)  # still level with the wall's solid part
    clearance = np.minimum(slab(pos[:, 0]), slab(ahead[:, 0]))
    expected = k * np.clip(1 - clearance / margin, 0, 1)
    got = np.asarray(traj.metrics["reward/clear"])[: hit + 1, 0]
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-5)
    plain = k * np.clip(1 - slab(pos[:, 0]) / margin, 0, 1)
    assert np.any(got < plain - 1e-3)  # the look-ahead charged steps the clearance alone did not
    assert got[hit] == pytest.approx(k)


@pytest.mark.slow
def test_leaving_the_goal_costs_k_leave():
    env = make_env(scenario="6x6", backend="rigid", episode_steps=120)
    lay = with_start(arena.scenario("6x6"), [-2.2, -1.5], goal=[-1.4, -1.5])  # starts 0.8 m off
    states = batch_reset_to(env, [lay])
    actions = np.zeros((120, 1, 2), np.float32)
    actions[:60, 0, 0] = -0.5  # fly away from the goal, out of its radius
    _, traj = rollout_fn(env)(states, jnp.asarray(actions))
    goal = np.asarray(traj.metrics["reward/goal"][:, 0])
    assert np.count_nonzero(goal == -3.0) == 1 and not np.any(goal > 0)  # started inside: no k_goal


@pytest.mark.slow
@pytest.mark.parametrize("exact", [False, True])
def test_final_obs_lidar(exact):
    """By default final_obs reuses the previous step's scan; exact_final_obs rescans."""
    env = make_env(scenario="6x6", backend="rigid", episode_steps=4, exact_final_obs=exact)
    lay = arena.scenario("6x6")
    states = batch_reset_to(env, [lay])
    _, traj = rollout_fn(env)(states, jnp.full((4, 1, 2), 1.0))
    assert float(traj.done[-1, 0]) == 1.0
    final_scan = np.asarray(traj.info["final_obs"][-1, 0, 4:421])
    previous_scan = np.asarray(traj.obs[-2, 0, 4:421])
    if exact:
        assert not np.allclose(final_scan, previous_scan)
        np.testing.assert_allclose(final_scan, previous_scan, atol=0.05)  # moved a few cm
    else:
        np.testing.assert_allclose(final_scan, previous_scan, atol=1e-6)
    np.testing.assert_allclose(traj.info["final_obs"][:-1], traj.obs[:-1])


@pytest.mark.slow
def test_same_key_same_rollout():
    env = make_env(scenario="random", backend="rigid")
    keys = jax.random.split(jax.random.PRNGKey(9), 4)
    actions = jax.random.uniform(jax.random.PRNGKey(10), (50, 4, 2), minval=-1, maxval=1)
    a = rollout_fn(env)(jax.vmap(env.reset)(keys), actions)[1]
    b = rollout_fn(env)(jax.vmap(env.reset)(keys), actions)[1]
    np.testing.assert_array_equal(a.obs, b.obs)


@pytest.mark.slow
def test_brax_acting_drives_navenv():
    # brax's EpisodeWrapper adds its own info keys; NavEnv must carry them through its reset.
    env = VmapWrapper(EpisodeWrapper(make_env(scenario="6x6", backend="rigid"), 800, 1))
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), 4))

    def policy(obs, key):
        return jax.random.uniform(key, obs.shape[:-1] + (2,), minval=-1, maxval=1), {}

    final, data = jax.jit(functools.partial(
        acting.generate_unroll, env, policy=policy, unroll_length=10, extra_fields=("truncation",)))(
        state, key=jax.random.PRNGKey(1))
    assert data.observation.shape == (10, 4, 423) and data.action.shape == (10, 4, 2)
    assert data.extras["state_extras"]["truncation"].shape == (10, 4)
    assert np.isfinite(np.asarray(data.reward)).all()


@pytest.mark.parametrize("kwargs,field", [
    (dict(scenario="7x7"), "env.scenario"), (dict(episode_steps=0), "env.episode_steps"),
    (dict(backend="bullet"), "env.backend"), (dict(control_period_s=0.0205), "env.control_period_s"),
])
def test_bad_config_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        NavEnv(EnvConfig(**kwargs))


# ------------------------------------------------------------------ the observation frame


class WorldFrameAsBefore(NavEnv):
    """The reference for obs_frame="world": NavEnv's observation and command written as they
    were before the option existed (world-frame goal offset and velocity, action * scale)."""

    def _observe(self, layout, kin, prev_action, ranges, info, memory=None):
        assert memory is None  # the paper's observation: no scan memory
        position, velocity = self.randomization.estimate(info.randomization, kin.position,
                                                         kin.velocity)
        return self.obs_layout.encode({"goal": layout.goal - position[:2],
                                       "velocity": velocity[:2], "lidar": ranges,
                                       "prev_action": prev_action}, jnp)

    def _command(self, phys, action, ranges):  # the limiter is off (the default) in both
        return action * self.config.max_speed_cmd_mps


def rotation(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


def quat_yaw_np(q):
    w, x, y, z = np.asarray(q, np.float64)
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


@pytest.mark.slow
@pytest.mark.parametrize("randomized", [False, True], ids=["nominal", "randomized"])
def test_world_frame_is_bit_for_bit_the_old_program(randomized, fresh_seed):
    """obs_frame="world" (the default) steps exactly as the env did before the option: every
    observation, reward and physics state of random flights with auto-resets (and, randomized,
    with estimate noise, latency and start heading offsets) equals the reference's bit for bit."""
    rz = (RandomizationConfig(pos_noise=(0.0, 0.05), vel_noise=(0.0, 0.1), obs_latency=(0, 2),
                              action_latency=(0, 1), yaw_offset_deg=(0.0, 30.0))
          if randomized else RandomizationConfig())
    cfg = EnvConfig(scenario="random", backend="rigid", episode_steps=15, randomization=rz)
    assert cfg.obs_frame == "world"
    n, steps = 6, 40
    keys = jax.random.split(jax.random.PRNGKey(fresh_seed), n)
    actions = jax.random.uniform(jax.random.PRNGKey(fresh_seed + 1), (steps, n, 2), minval=-1.2,
                                 maxval=1.2)
    runs = []
    for env in (NavEnv(cfg), WorldFrameAsBefore(cfg)):
        _, traj = rollout_fn(env)(jax.jit(jax.vmap(env.reset))(keys), actions)
        runs.append(traj)
    new, old = runs
    assert float(new.done.sum()) > 0  # the flights crossed auto-resets
    for leaf_new, leaf_old in zip(jax.tree_util.tree_leaves((new.obs, new.reward, new.info["final_obs"],
                                                              new.pipeline_state)),
                                  jax.tree_util.tree_leaves((old.obs, old.reward, old.info["final_obs"],
                                                              old.pipeline_state))):
        np.testing.assert_array_equal(np.asarray(leaf_new), np.asarray(leaf_old))


@pytest.mark.slow
def test_heading_frame_observation_and_command_by_hand(fresh_seed):
    """obs_frame="heading" at a random heading: the goal and velocity fields are R(-yaw) of the
    world values, the scan and the previous action unchanged, and the controller receives the
    world command R(yaw) action max_speed."""
    rng = np.random.default_rng(fresh_seed)
    env = make_env(scenario="6x6", backend="rigid", obs_frame="heading")
    # A start 1.2 m or more from every wall, a goal drawn anywhere in the arena.
    lay = with_start(arena.scenario("6x6", jax.random.PRNGKey(fresh_seed)), [-1.8, 0.0]).replace(
        start_yaw=jnp.float32(rng.uniform(-np.pi, np.pi)))
    state = jax.jit(env.reset_to)(lay, jax.random.PRNGKey(1))
    step = jax.jit(env.step)
    direction = rng.uniform(-np.pi, np.pi)
    for _ in range(int(rng.integers(15, 30))):  # under way, at a heading the controller holds
        action = jnp.asarray(rng.uniform(0.2, 0.3) * rotation(direction)[:, 0], jnp.float32)
        state = step(state, action)
    assert float(state.done) == 0
    kin = env.vehicle.kinematics(state.pipeline_state)
    yaw = quat_yaw_np(kin.quat)
    position, velocity = np.asarray(kin.position, np.float64), np.asarray(kin.velocity, np.float64)
    assert np.linalg.norm(velocity[:2]) > 0.2
    obs = np.asarray(state.obs)
    goal_world = np.asarray(lay.goal, np.float64) - position[:2]
    np.testing.assert_allclose(obs[0:2], rotation(-yaw) @ goal_world / 15.0, atol=2e-6)
    np.testing.assert_allclose(obs[2:4], rotation(-yaw) @ velocity[:2] / 5.0, atol=2e-6)
    scan = lidar.scan(lay, kin.position[:2], jnp.float32(yaw))
    np.testing.assert_allclose(obs[4:421], 2 * np.asarray(scan) / 5.0 - 1, atol=1e-5)
    np.testing.assert_array_equal(obs[421:], np.asarray(action))

    action = rng.uniform(-1, 1, 2)
    command = rotation(yaw) @ action * 3.0
    want, want_ctrl = jax.jit(env.vehicle.control_period)(
        state.pipeline_state, state.info["nav"].ctrl, jnp.asarray(command, jnp.float32))
    stepped = step(state, jnp.asarray(action, jnp.float32))
    got, got_ctrl = stepped.pipeline_state, stepped.info["nav"].ctrl
    # Apart from float32 rounding (two compilations): the acceleration setpoint answers a
    # command error at 4 m/s^2 per m/s, the velocity at about 0.1 m/s per m/s in one period.
    np.testing.assert_allclose(got_ctrl.accel_sp, want_ctrl.accel_sp, atol=1e-3)
    np.testing.assert_allclose(got.velocity, want.velocity, atol=1e-4)
    np.testing.assert_allclose(got.position, want.position, atol=2e-5)


@pytest.mark.slow
def test_heading_frame_flies_a_turned_arena_as_the_turned_flight(fresh_seed):
    """Equivariance: the committed policy flown in the heading frame through a 6x6 layout and
    through the same layout turned about the start by a random angle (start heading turned
    with it) flies the same path, turned; in the world frame it does not."""
    rng = np.random.default_rng(fresh_seed)
    angle = float(rng.choice([-1, 1]) * rng.uniform(np.deg2rad(15), np.deg2rad(60)))
    policy = load_policy("policies/cpu")
    base = scenario_layouts("6x6", 16, 0, policy.env_config.arena)
    base = jax.tree_util.tree_map(lambda x: x[int(rng.integers(16))], base)
    turned = arena.turned(base, angle, base.start)
    np.testing.assert_allclose(turned.start, base.start, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(turned.goal - turned.start),
                               np.linalg.norm(base.goal - base.start), rtol=1e-5)
    pair = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), base, turned)
    gap = {}
    for frame in ("heading", "world"):
        cfg = EnvConfig(**{**policy.env_config.__dict__, "obs_frame": frame, "episode_steps": 75})
        rollout = run_trials(policy, NavEnv(cfg), pair)
        alive = np.asarray(rollout.alive).all(axis=1)  # both flights still under way
        xy = np.asarray(rollout.position)[alive, :, :2]
        start = np.asarray(base.start)
        expected = start + (xy[:, 0] - start) @ rotation(angle).T
        gap[frame] = np.linalg.norm(xy[:, 1] - expected, axis=-1).max()
        if frame == "heading":
            assert alive.sum() >= 50
            assert np.linalg.norm(xy[-1, 0] - start) > 0.5  # it went somewhere
    # 1 cm: a beam within the rotation's rounding of a corner may read the wall in one flight and
    # miss it in the other, which moves an unsaturated action (the world frame's gap is 5 times that).
    assert gap["heading"] < 1e-2, gap
    assert gap["world"] > 0.05, gap
