"""Domain randomization (`mjxnav.task.randomize`, `EnvConfig.randomization`): every perturbation does
what it says, all-off leaves the environment as it was, both backends honour the vehicle's.

The environment tests fly one batch in one compiled program: each environment gets its own
explicit perturbation (`reset_to(..., perturbation)`) and is compared with the unperturbed one
beside it, on a fresh random start and fresh random commands.
"""

import dataclasses
import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers.seeds import fresh_rng

from mjxnav.sim import arena
from mjxnav.sim import control
from mjxnav.sim import lidar
from mjxnav.learn import ppo
from mjxnav.task import randomize
from mjxnav.config import (TRAINING_RANDOMIZATION, ConfigError, EnvConfig, LidarConfig,
                           RandomizationConfig, from_dict, preset, randomized, to_dict, validate)
from mjxnav.task.env import NavEnv
from mjxnav.sim.quadrotor import Disturbance

STRUCTURE = RandomizationConfig(obs_latency=(0, 3), action_latency=(0, 3))
"""Randomization on, with room for 3 steps of either latency; the tests set every value."""

CPU_POLICY = str(Path(__file__).resolve().parent.parent / "policies" / "cpu")
STEPS = 150
MOVING_STEPS = 60
"""Commands are random for this many steps, then zero (the vehicle stops well inside the room)."""

CASES = {
    "zero": {},
    "obs_latency": {"obs_latency": 2},
    "action_latency": {"action_latency": 3},
    "mass": {"mass_scale": 1.2},
    "thrust": {"thrust_scale": 0.9},
    "wind": {"wind_mps": [2.0, 0.0]},
    "yaw": {"yaw_offset_rad": 0.3},
    "lidar_offset": {"lidar_offset_rad": 0.3},
    "start_velocity": {"start_velocity_mps": [1.0, -0.5]},
    "estimate": {"pos_bias_m": 0.3, "vel_bias_mps": 0.2},
}
HOVERING = ("mass", "thrust", "wind")
"""Cases flown with zero commands throughout."""


def perturbation(**values):
    p = randomize.nominal()
    return p.replace(**{k: jnp.asarray(v, getattr(p, k).dtype) for k, v in values.items()})


@functools.lru_cache(maxsize=None)
def rollout_fn(env):
    def run(layouts, keys, perturbations, actions):
        if perturbations is None:
            states = jax.vmap(env.reset_to)(layouts, keys)
        else:
            states = jax.vmap(env.reset_to)(layouts, keys, perturbations)

        def body(s, a):
            s = jax.vmap(env.step)(s, a)
            return s, (s.obs, s.reward, s.info["nav"].final_position, s.info["nav"].final_velocity,
                       s.pipeline_state.rotor_thrust, s.info["nav"].randomization, s.done)

        return states, jax.lax.scan(body, states, actions)[1]

    return jax.jit(run)


@pytest.fixture(scope="module")
def flights():
    rng, seed = fresh_rng()
    n = len(CASES)
    base = arena.scenario("6x6")
    start = np.array([rng.uniform(-1.3, -1.0), rng.uniform(-0.5, 0.5)], np.float32)
    layout = base.replace(start=jnp.asarray(start), start_yaw=jnp.float32(rng.uniform(-np.pi, np.pi)))
    layouts = jax.tree_util.tree_map(lambda x: jnp.stack([x] * n), layout)
    keys = jnp.stack([jax.random.PRNGKey(seed)] * n)  # the same streams: only the perturbation differs
    actions = np.zeros((STEPS, n, 2), np.float32)
    heading = rng.uniform(0, 2 * np.pi)
    moving = (0.2 * np.array([np.cos(heading), np.sin(heading)])
              + rng.uniform(-0.05, 0.05, (MOVING_STEPS, 1, 2))).astype(np.float32)
    for i, name in enumerate(CASES):
        if name not in HOVERING:
            actions[:MOVING_STEPS, i] = moving[:, 0]
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[perturbation(**v) for v in CASES.values()])
    env = NavEnv(EnvConfig(scenario="6x6", backend="rigid", episode_steps=400, randomization=STRUCTURE))
    reset, (obs, reward, pos, vel, thrust, proc, done) = rollout_fn(env)(layouts, keys, stacked,
                                                                         jnp.asarray(actions))
    out = {name: {"obs": np.concatenate([np.asarray(reset.obs[i])[None], np.asarray(obs[:, i])]),
                  "reward": np.asarray(reward[:, i]), "position": np.asarray(pos[:, i]),
                  "velocity": np.asarray(vel[:, i]), "rotor_thrust": np.asarray(thrust[:, i]),
                  "done": np.asarray(done[:, i]),
                  "processes": jax.tree_util.tree_map(lambda x: np.asarray(x[:, i]), proc),
                  "reset": jax.tree_util.tree_map(lambda x: np.asarray(x[i]), reset)}
           for i, name in enumerate(CASES)}
    out["layout"], out["env"], out["keys"], out["actions"] = layout, env, keys, actions
    return out


def sensed(obs):
    return obs[..., :-2]


@pytest.mark.slow
def test_zero_perturbation_flies_like_the_nominal_environment(flights):
    """Randomization on with every value zero against the nominal program, step by step from
    the same state: equal up to float rounding (the physics then reads the mass and gains as
    arrays, not constants). One nominal step is compiled, not a second rollout."""
    zero = flights["zero"]
    assert np.abs(zero["position"][:, :2] - zero["position"][0, :2]).max() > 0.2  # it flew
    nominal = NavEnv(EnvConfig(scenario="6x6", backend="rigid", episode_steps=400))
    state = jax.jit(nominal.reset_to)(flights["layout"], flights["keys"][0])
    np.testing.assert_allclose(state.obs, zero["obs"][0], atol=1e-6)
    step = jax.jit(nominal.step)
    ranges = nominal.obs_layout.slice("lidar")
    others = np.r_[0:ranges.start, ranges.stop:nominal.observation_size]
    for t in range(40):
        state = step(state, jnp.asarray(flights["actions"][t, 0]))
        obs = np.asarray(state.obs)
        np.testing.assert_allclose(obs[others], zero["obs"][t + 1][others], atol=1e-5)
        # A beam that grazes a wall magnifies the rounding of the position by 1 / sin(incidence)
        # (seed 1416326313: one beam of 417 off by 2.9e-5 of the scaled range, 73 um, while
        # everything else agreed to 1e-5), so the ranges get 2e-4 (0.5 mm). A beam that passes
        # within the rounding of a corner may hit the wall in one program and miss it in the
        # other, by any amount: up to two beams a step may differ more.
        off = np.abs(obs[ranges] - zero["obs"][t + 1][ranges]) > 2e-4
        assert off.sum() <= 2, f"step {t}: beams {np.flatnonzero(off).tolist()} differ by more than 2e-4"
        np.testing.assert_allclose(state.reward, zero["reward"][t], atol=1e-5)


def test_all_off_is_the_nominal_program():
    """All ranges off, whatever the other settings: no perturbation state, and the very program
    of the default config (bit for bit the environment before randomization existed)."""
    assert not EnvConfig().randomization.enabled and STRUCTURE.enabled
    off = RandomizationConfig(gust_time_constant_s=3.0, wind_drag_per_s=1.0, bias_time_constant_s=2.0)
    assert not off.enabled
    env = NavEnv(EnvConfig(scenario="6x6", backend="rigid"))
    off_env = NavEnv(EnvConfig(scenario="6x6", backend="rigid", randomization=off))
    state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    assert state.info["nav"].randomization == () and env.randomization.enabled is False
    key, action = jax.random.PRNGKey(0), jnp.zeros(2)
    programs = [str(jax.make_jaxpr(lambda k, a, e=e: e.step(e.reset(k), a))(key, action))
                for e in (env, off_env)]
    assert programs[0] == programs[1]
    with pytest.raises(ValueError, match="randomization on"):
        jax.eval_shape(env.reset_to, arena.scenario("6x6"), jax.random.PRNGKey(0), randomize.nominal())


def test_observation_latency_delays_the_sensed_observation_by_exactly_k_steps(flights):
    zero, late = flights["zero"]["obs"], flights["obs_latency"]["obs"]
    np.testing.assert_array_equal(sensed(late[2:]), sensed(zero[:-2]))
    np.testing.assert_array_equal(sensed(late[:3]), np.broadcast_to(sensed(zero[0]), (3, 421)))
    np.testing.assert_array_equal(late[:, -2:], zero[:, -2:])  # its own previous action is current
    np.testing.assert_array_equal(flights["obs_latency"]["position"], flights["zero"]["position"])


def test_action_latency_delays_the_flight_by_exactly_k_steps(flights):
    zero, late = flights["zero"]["position"], flights["action_latency"]["position"]
    np.testing.assert_allclose(late[:3], np.broadcast_to(late[0], (3, 3)), atol=1e-5)  # hovering
    np.testing.assert_allclose(late[3:], zero[:-3], atol=1e-4)
    assert np.abs(late[3:MOVING_STEPS] - late[:MOVING_STEPS - 3]).max() > 1e-2


def test_mass_and_thrust_change_the_hover_thrust_as_expected(flights, quads):
    hover = quads["rigid"].hover_thrust_n.sum()
    for name, ratio in (("mass", 1.2), ("thrust", 1 / 0.9)):
        thrust = flights[name]["rotor_thrust"].sum(axis=-1)
        np.testing.assert_allclose(thrust[-10:], ratio * hover, rtol=5e-3)
        altitude = flights[name]["position"][:, 2]
        assert altitude.min() < 0.95 and altitude[-1] > altitude[-10]  # it sagged, and climbs back


def test_wind_pushes_the_vehicle_downwind(flights):
    drift = flights["wind"]["position"][:, :2] - flights["wind"]["position"][0, :2]
    velocity = flights["wind"]["velocity"][:, :2]
    assert drift[50, 0] > 0.1 and velocity[20, 0] > 0.05  # 2 m/s along +x: about 0.6 m/s^2
    assert np.abs(drift[:, 1]).max() < 0.02 and drift[-1, 0] > drift[50, 0]


def test_yaw_and_lidar_offsets_turn_the_scan(flights):
    layout, beams = flights["layout"], 417
    expected = 2 * np.asarray(jax.jit(lidar.scan)(layout, layout.start, layout.start_yaw + 0.3)) / 5.0 - 1
    for name, heading in (("yaw", layout.start_yaw + 0.3), ("lidar_offset", layout.start_yaw)):
        reset = flights[name]["reset"]
        np.testing.assert_allclose(reset.obs[4:4 + beams], expected, atol=1e-5)
        yaw = float(control.quat_yaw(jnp.asarray(reset.pipeline_state.quat)))
        assert abs(np.angle(np.exp(1j * (yaw - float(heading))))) < 1e-5


def test_start_velocity(flights):
    reset = flights["start_velocity"]["reset"]
    np.testing.assert_allclose(reset.pipeline_state.velocity, [1.0, -0.5, 0.0], atol=1e-6)
    np.testing.assert_allclose(reset.obs[2:4], np.array([1.0, -0.5]) / 5.0, atol=1e-6)
    assert flights["start_velocity"]["velocity"][0, 0] > 0.5  # still moving after one step


def test_state_estimate_error_enters_the_observation_and_the_velocity_loop(flights):
    est, layout = flights["estimate"], flights["layout"]
    # The biased flight drifts by 1-2 m and may reach the boundary: everything is compared up to
    # the step where either flight ends (the observation after it is the next episode's).
    ended = np.cumsum(np.maximum(est["done"], flights["zero"]["done"])) > 0
    flown = int(np.argmax(ended)) if ended.any() else len(ended)
    assert flown >= 50, f"flight ended after {flown} steps"
    proc = est["processes"].processes  # the recorded randomize.Episode's running processes
    err_p, err_v = proc.pos_error_m[:flown], proc.vel_error_mps[:flown]
    position, velocity, obs = est["position"][:flown, :2], est["velocity"][:flown, :2], est["obs"][1:flown + 1]
    goal = np.clip((np.asarray(layout.goal) - (position + err_p)) / 15.0, -1, 1)
    np.testing.assert_allclose(obs[:, :2], goal, atol=1e-5)
    np.testing.assert_allclose(obs[:, 2:4], np.clip((velocity + err_v) / 5.0, -1, 1), atol=1e-5)
    # The slow biases are random processes (std 0.3 m and 0.2 m/s): small draws happen, zero
    # ones do not.
    assert np.abs(err_p).max() > 0.005 and np.abs(err_v).max() > 0.003
    # The controller tracks the command with the biased velocity, so the true velocity is off by
    # minus the error, and the flight departs from the unbiased one by minus its integral, through
    # the velocity loop's lag (about 0.25 s). The error may change sign, so the departure is
    # checked against that integral, not against the error's size.
    integral = -np.cumsum(err_v, axis=0) * 0.02
    expected, lagged = np.zeros_like(integral), np.zeros(2, np.float32)
    for t, target in enumerate(integral):  # a first-order lag of 0.25 s at the 50 Hz step
        lagged = lagged + 0.02 / (0.25 + 0.02) * (target - lagged)
        expected[t] = lagged
    departure = position - flights["zero"]["position"][:flown, :2]
    # Over 400 fresh seeds the residual stayed under 0.12 of the error's peak (5 of them flights
    # that ended early). Without the error in the loop it would be the whole expected departure,
    # 0.22-2.5 times that peak over those seeds, and with the error's sign flipped twice that.
    peak = np.abs(err_v).max()
    assert np.abs(departure - expected).max() < 0.2 * peak


def test_lidar_noise_and_dropout_statistics():
    rng, seed = fresh_rng()
    cfg = LidarConfig()
    true = jnp.asarray(rng.uniform(0.5, 4.0, (417,)).astype(np.float32)).at[:50].set(5.0)
    p = perturbation(lidar_noise_m=0.05, lidar_noise_frac=0.02, lidar_dropout=0.1)
    keys = jax.random.split(jax.random.PRNGKey(seed), 400)
    scans = np.asarray(jax.jit(jax.vmap(lambda k: randomize.corrupt_scan(true, k, p, cfg)))(keys))
    dropped = scans[:, 50:] == 5.0
    assert abs(dropped.mean() - 0.1) < 0.01
    assert np.all(scans[:, :50] == 5.0)  # misses stay misses
    kept = np.where(dropped, np.nan, scans[:, 50:])
    std = 0.05 + 0.02 * np.asarray(true[50:])
    z = (kept - np.asarray(true[50:])) / std
    assert abs(np.nanmean(z)) < 0.02 and abs(np.nanstd(z) - 1.0) < 0.02


def test_ground_hits_of_a_tilted_scan():
    cfg = LidarConfig()
    flat = jnp.full((417,), 4.0)
    hits = jax.jit(lambda q: randomize.ground_hits(flat, q, 1.0, randomize.nominal(), cfg))
    level = hits(control.quat_from_yaw(0.7))
    np.testing.assert_allclose(level, flat, rtol=1e-6)
    pitch = 0.5  # nose down: body y axis, positive pitch in FLU turns x toward -z
    quat = jnp.array([np.cos(pitch / 2), 0.0, np.sin(pitch / 2), 0.0], jnp.float32)
    tilted = np.asarray(hits(quat))
    ahead = int(np.argmin(np.abs(np.asarray(lidar.beam_angles(cfg)))))
    np.testing.assert_allclose(tilted[ahead], 1.0 / np.sin(pitch), rtol=1e-4)  # the floor, 2.09 m
    side = int(np.argmin(np.abs(np.asarray(lidar.beam_angles(cfg)) - np.pi / 2)))
    np.testing.assert_allclose(tilted[side], 4.0, rtol=1e-3)  # the side beams stay level


def test_gauss_markov_processes_have_the_configured_statistics():
    rng, seed = fresh_rng()
    cfg = RandomizationConfig(gust_time_constant_s=0.5, bias_time_constant_s=0.5)
    p = perturbation(gust_std_mps=0.8, pos_bias_m=0.3, vel_noise_mps=0.1)
    n, steps, dt = 2048, 150, 0.02  # the lag-25 correlation's spread is then 0.007, a seventh of its bound

    def run(key):
        k0, k1 = jax.random.split(key)
        proc = randomize.start(k0, p, cfg, 4)

        def body(c, k):
            c = randomize.advance(k, c, p, cfg, dt)
            return c, (c.gust_mps[0], c.pos_bias_m[0], c.vel_error_mps[0])

        return jax.lax.scan(body, proc, jax.random.split(k1, steps))[1]

    gust, bias, vel_err = (np.asarray(x) for x in
                           jax.jit(jax.vmap(run))(jax.random.split(jax.random.PRNGKey(seed), n)))
    assert abs(gust.std() - 0.8) < 0.08 and abs(bias.std() - 0.3) < 0.03
    assert abs(vel_err.std() - 0.1) < 0.005 and abs(np.corrcoef(vel_err[:, :-1].ravel(), vel_err[:, 1:].ravel())[0, 1]) < 0.03
    lag = 25  # one correlation time
    corr = np.corrcoef(gust[:, :-lag].ravel(), gust[:, lag:].ravel())[0, 1]
    assert abs(corr - np.exp(-1)) < 0.05


def test_draws_lie_in_their_ranges_and_differ_per_draw():
    rng, seed = fresh_rng()
    rz = TRAINING_RANDOMIZATION
    p = jax.jit(jax.vmap(lambda k: randomize.draw(k, rz)))(jax.random.split(jax.random.PRNGKey(seed), 512))
    assert np.all((p.mass_scale >= 0.8) & (p.mass_scale <= 1.2)) and np.std(p.mass_scale) > 0.05
    assert set(np.unique(p.obs_latency)) == {0, 1, 2, 3} and set(np.unique(p.action_latency)) == {0, 1, 2, 3}
    speed = np.linalg.norm(p.wind_mps, axis=-1)
    assert speed.max() <= 1.5 + 1e-6 and np.std(np.arctan2(p.wind_mps[:, 1], p.wind_mps[:, 0])) > 1.0
    yaw = np.degrees(p.yaw_offset_rad)
    assert np.abs(yaw).max() <= 20 + 1e-4 and (yaw < 0).mean() > 0.3 and (yaw > 0).mean() > 0.3


@pytest.mark.slow
def test_vehicle_perturbations_agree_between_backends(quads):
    """Mass, thrust coefficient, motor lag and an external force: MJX (per-environment model
    fields and xfrc_applied) and the rigid body fly the same 0.3 s under fixed rotor commands;
    the same commands without the disturbance (the last n rows) fly elsewhere."""
    rng, seed = fresh_rng()
    n, substeps = 3, 300
    ones, zeros3 = np.ones(n), np.zeros((n, 3))
    # The force is 0.5-1 N in a random direction: a near-zero draw could be cancelled by the mass
    # and thrust scales and leave a row within 5 mm of its reference (about 0.3 % of runs with
    # a force drawn per axis in [-1, 1] N).
    bearing = rng.uniform(-np.pi, np.pi, n)
    force = rng.uniform(0.5, 1.0, n)[:, None] * np.c_[np.cos(bearing), np.sin(bearing)]
    disturbance = Disturbance(
        mass_scale=np.r_[rng.uniform(0.8, 1.2, n), ones],
        thrust_scale=np.r_[rng.uniform(0.9, 1.1, n), ones],
        motor_tau_scale=np.r_[rng.uniform(0.7, 1.3, n), ones],
        force_n=np.r_[np.c_[force, np.zeros(n)], zeros3],
        velocity_error_mps=np.zeros((2 * n, 3)),
    )
    disturbance = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), disturbance)
    commands = quads["rigid"].hover_thrust_n * rng.uniform(0.9, 1.15, (n, 4))
    commands = jnp.asarray(np.r_[commands, commands], jnp.float32)
    out = {}
    for backend, quad in quads.items():
        def fly(d, cmd, quad=quad):
            state, _ = quad.init(jnp.array([0.0, 0.0, 1.0]), 0.3)

            def body(s, _):
                s = quad.physics_step(s, cmd, None, d)
                k = quad.kinematics(s)
                return s, jnp.concatenate([k.position, k.velocity, k.body_rates, k.rotor_thrust])

            return jax.lax.scan(body, state, None, length=substeps)[1]

        out[backend] = np.asarray(jax.jit(jax.vmap(fly))(disturbance, commands))
    rigid = out["rigid"]
    assert np.linalg.norm(rigid[:n, -1, :3] - rigid[n:, -1, :3], axis=-1).min() > 0.005  # it matters ...
    np.testing.assert_allclose(out["mjx"], rigid, atol=1e-4)  # ... and both backends agree


@pytest.mark.parametrize("field, value, message", [
    ("mass", (0.1, -0.1), "env.randomization.mass must be a pair of numbers low <= high within [-0.5, 0.5]"),
    ("obs_latency", (0, 4), "env.randomization.obs_latency must be a pair of whole numbers"),
    ("lidar_dropout", (0.0, 1.0), "env.randomization.lidar_dropout"),
    ("gust_time_constant_s", 0.0, "env.randomization.gust_time_constant_s must be > 0"),
])
def test_bad_ranges_are_refused_naming_the_field(field, value, message):
    """A config checks itself: the bad range cannot be built, by hand or from a hand-edited file."""
    pattern = message.replace("[", r"\[").replace("]", r"\]")
    with pytest.raises(ConfigError, match=pattern):
        dataclasses.replace(RandomizationConfig(), **{field: value})
    data = to_dict(EnvConfig())
    data["randomization"][field] = list(value) if isinstance(value, tuple) else value
    with pytest.raises(ConfigError, match=pattern):
        from_dict(EnvConfig, data)


@pytest.mark.slow
def test_tiny_preset_trains_under_randomization_drawn_per_episode_and_env():
    rng, seed = fresh_rng()
    cfg = randomized(preset("tiny"))
    cfg = validate(dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, episode_steps=10)))
    env = NavEnv(cfg.env)
    trainer = ppo.make_train(cfg, env)
    state = jax.jit(trainer.init)(jax.random.PRNGKey(seed))
    first = jax.device_get(state.env_state.info["nav"].randomization.perturbation)
    params = jax.device_get(state.params)
    state, metrics = jax.jit(trainer.chunk)(state)  # 32 steps: every env starts 3 more episodes
    later = jax.device_get(state.env_state.info["nav"].randomization.perturbation)
    assert len(np.unique(first.mass_scale)) == cfg.ppo.num_envs  # each env its own draw ...
    assert np.all(later.mass_scale != first.mass_scale)  # ... and each episode
    assert np.all(later.wind_mps != first.wind_mps)
    assert all(np.isfinite(np.asarray(v)).all() for v in jax.tree_util.tree_leaves(metrics))
    moved = jax.tree_util.tree_map(lambda a, b: np.abs(np.asarray(a) - b).max(), state.params, params)
    assert max(jax.tree_util.tree_leaves(moved)) > 0


@pytest.mark.parametrize("spec, message", [
    ("mass=0.9", "--perturb mass must be a pair of numbers low <= high within [-0.5, 0.5] (got (0.9, 0.9))"),
    ("obs_latency=1.5", "--perturb obs_latency must be a whole number or LOW:HIGH (got '1.5')"),
    ("wind", "--perturb must be NAME=VALUE with NAME one of lidar_noise,"),
    ("lidar_ground_hits=2", "--perturb lidar_ground_hits must be 0, 1, true or false"),
])
def test_evaluate_perturb_bad_input_is_one_line_and_status_2(spec, message, capsys, tmp_path):
    from mjxnav.cli import evaluate

    assert evaluate.main(["--policy", CPU_POLICY, "--perturb", spec, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: " + message)


def test_evaluate_perturb_parses_fixed_values_and_ranges():
    from mjxnav.cli.evaluate import parse_perturbations

    cfg = parse_perturbations(["lidar_noise=0.05", "obs_latency=2", "mass=-0.15:0.15", "gust=1",
                               "lidar_ground_hits=true"])
    assert cfg.lidar_noise == (0.05, 0.05) and cfg.obs_latency == (2, 2) and cfg.gust == (1.0, 1.0)
    assert cfg.mass == (-0.15, 0.15) and cfg.lidar_ground_hits and cfg.enabled
    assert not parse_perturbations(["off"], TRAINING_RANDOMIZATION).enabled


def test_robustness_sweep_points_tables_and_figure(tmp_path):
    from experiments import robustness

    pts = robustness.points()
    assert [p[0] for p in pts[:2]] == ["zero", "moderate"] and not pts[0][3].enabled
    assert len(pts) == 2 + sum(len(v) for v in robustness.SWEEP.values())
    assert set(robustness.SWEEP) | {"lidar_ground_hits"} >= set(robustness.UNITS)
    summary = {"success_rate": 0.9, "success_ci95": [0.8, 0.95], "collision_rate": 0.1,
               "collision_ci95": [0.05, 0.2], "timeout_rate": 0.0, "timeout_ci95": [0.0, 0.04],
               "time_to_goal_s": 1.5}
    sweep = {k: list(robustness.SWEEP[k]) for k in ("mass", "obs_latency")}
    doc = {"policy": "p", "scenario": "6x6", "trials_per_point": 100, "seed": 0, "command": "c",
           "sweep": sweep, "units": robustness.UNITS, "moderate": {"ranges": robustness.MODERATE},
           "summaries": {label: summary for label in ["nominal"] + [p[0] for p in pts]}}
    text = robustness.markdown(doc)
    assert "| mass (relative) | -0.2 | 90 % [80, 95] |" in text and "moderate grid: lidar_noise 0.05" in text
    assert robustness.figure(doc, tmp_path / "success.png").stat().st_size > 5_000
    assert robustness.main(["--policy", CPU_POLICY, "--only", "nonsense"]) == 2


def test_robustness_drift_table_bins_the_trials(fresh_seed):
    """drift_table against counting by hand on random drifts and outcomes; the markdown shows it."""
    from experiments import robustness
    from mjxnav.evaluation.stats import wilson_interval

    rng = np.random.default_rng(fresh_seed)
    n = 300
    drift = rng.uniform(0, 25, n)
    success = (rng.random(n) < 0.7).astype(np.float32)
    collision = (1 - success) * (rng.random(n) < 0.5)
    rows = robustness.drift_table({"max_heading_drift_deg": drift, "success": success,
                                   "collision": collision})
    assert [(r["lo_deg"], r["hi_deg"]) for r in rows] == list(zip(robustness.DRIFT_BINS[:-1],
                                                                  robustness.DRIFT_BINS[1:]))
    assert sum(r["trials"] for r in rows) == n
    for r in rows:
        hit = (drift >= r["lo_deg"]) & (drift < r["hi_deg"])
        assert r["trials"] == hit.sum()
        assert r["success_rate"] == pytest.approx(success[hit].mean())
        assert r["collision_ci95"] == pytest.approx(wilson_interval(int(collision[hit].sum()), int(hit.sum())))
    empty = robustness.drift_table({"max_heading_drift_deg": np.array([1.0]), "success": np.ones(1),
                                    "collision": np.zeros(1)})
    assert empty[0]["success_rate"] == 1.0 and empty[1]["trials"] == 0 and empty[1]["success_rate"] is None
    summary = {"success_rate": 1.0, "success_ci95": [0.8, 1.0], "collision_rate": 0.0,
               "collision_ci95": [0.0, 0.2], "timeout_rate": 0.0, "timeout_ci95": [0.0, 0.2],
               "time_to_goal_s": 1.5, "heading_drift_deg": 1.0, "heading_drift_p90_deg": 1.0,
               "heading_drift_max_deg": 1.0}
    doc = {"policy": "p", "scenario": "6x6", "trials_per_point": 1, "seed": 0, "command": "c",
           "sweep": {}, "units": robustness.UNITS, "moderate": {"ranges": robustness.MODERATE},
           "summaries": {k: summary for k in ("nominal", "zero", "moderate")}, "heading_drift": empty}
    text = robustness.markdown(doc)
    assert "| 0 to 2 | 1 | 100 % [" in text and "| 2 to 5 |" not in text


@pytest.mark.parametrize("module", ["robustness", "heading_frame"])
def test_experiment_clis_name_a_bad_scenario(module, capsys):
    import importlib

    main = importlib.import_module(f"experiments.{module}").main
    assert main(["--policy", CPU_POLICY, "--scenario", "7x7"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --scenario must be one of ") and "6x6" in err and "'7x7'" in err
    assert "\n" not in err


@pytest.mark.slow
def test_robustness_points_fly_with_their_perturbations():
    """`fly_points` end to end on a few short flights: every point's per-trial outcomes, in
    batches that wrap round (and the per-trial perturbations reach run_trials as such)."""
    from experiments import robustness
    from mjxnav.learn.checkpoint import load_policy
    from mjxnav.evaluation.trials import scenario_layouts

    policy = load_policy(CPU_POLICY)
    cfg = dataclasses.replace(policy.env_config, episode_steps=10)
    layouts = scenario_layouts("6x6", 3, 0, cfg.arena)
    pts = robustness.points({"yaw_offset_deg": (10.0, 30.0)})
    out = robustness.fly_points(policy, cfg, layouts, pts, 0, batch=5, progress=lambda s: None)
    assert list(out) == [p[0] for p in pts]
    assert all(v["success"].shape == (3,) and np.all(v["length"] > 0) for v in out.values())


@pytest.mark.slow
def test_heading_frame_experiment_end_to_end(tmp_path):
    """experiments.heading_frame on one layout: the table, and at offset 0 all three variants
    are the same flight."""
    import json

    from experiments import heading_frame

    doc = heading_frame.run(CPU_POLICY, trials=1, out_dir=tmp_path, offsets_deg=(0.0, 20.0), argv=[])
    saved = json.loads((tmp_path / "results.json").read_text())
    assert list(saved["rows"]) == ["0", "20"] and saved["flights_per_row"] == 2
    row = doc["rows"]["0"]
    assert row["same_outcome"] == 2
    assert len({row[v]["success_rate"] for v in heading_frame.VARIANTS}) == 1
    assert "| +-20 deg |" in (tmp_path / "results.md").read_text()
    assert heading_frame.main(["--policy", CPU_POLICY, "--trials", "0"]) == 2
