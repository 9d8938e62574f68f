"""`python -m mjxnav.evaluate` end to end on a tiny trained policy: metric ranges, JSON shape,
figures, reproducibility, bad input; and `python -m mjxnav.render` on the same policy."""

import json
import math

import jax
import numpy as np
import pytest

from mjxnav.learn import checkpoint
from mjxnav import evaluation
from mjxnav.evaluation import trials
from mjxnav.cli import evaluate as evaluate_cli
from mjxnav.learn import ppo
from mjxnav.cli import render
from mjxnav.config import ArenaConfig, preset
from mjxnav.task.env import NavEnv

SCENARIOS = ("6x6", "random", "env1")
TRIALS = 3


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory):
    """A policy trained for 4 iterations of the tiny preset (seconds), saved as train.py does."""
    cfg = preset("tiny")
    trainer = ppo.make_train(cfg, NavEnv(cfg.env))
    state = trainer.init(jax.random.PRNGKey(0))
    for _ in range(trainer.num_chunks):
        state, _ = trainer.train_chunk(state)
    out = tmp_path_factory.mktemp("policy")
    checkpoint.save_policy(out, state.params, cfg)
    return out


@pytest.fixture(scope="module")
def cli_run(policy_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval")
    code = evaluate_cli.main(["--policy", str(policy_dir), "--scenarios", ",".join(SCENARIOS),
                          "--trials", str(TRIALS), "--seed", "7", "--out", str(out)])
    assert code == 0
    return out


def _in(x, lo, hi):
    return x is not None and math.isfinite(x) and lo <= x <= hi


@pytest.mark.slow
def test_results_json_shape(cli_run, policy_dir):
    doc = json.loads((cli_run / "results.json").read_text())
    assert {"scenarios", "policy", "trials", "seed", "versions", "device", "deterministic"} <= set(doc)
    assert doc["trials"] == TRIALS and doc["seed"] == 7 and doc["deterministic"] is True
    assert str(policy_dir) in doc["policy"]
    assert {"jax", "mujoco", "mujoco-mjx", "brax", "flax"} <= set(doc["versions"])
    assert set(doc["scenarios"]) == set(SCENARIOS)


def test_every_metric_in_range(cli_run):
    cfg = preset("tiny").env
    episode_s = cfg.episode_steps * cfg.control_period_s
    doc = json.loads((cli_run / "results.json").read_text())
    for name, s in doc["scenarios"].items():
        assert s["trials"] == TRIALS, name
        total = 0.0
        for rate in ("success", "collision", "timeout"):
            r = s[f"{rate}_rate"]
            lo, hi = s[f"{rate}_ci95"]
            assert _in(r, 0, 1) and 0 <= lo <= r <= hi <= 1, (name, rate)
            assert r * TRIALS == pytest.approx(round(r * TRIALS)), (name, rate)
            total += r
        assert total == pytest.approx(1.0), name
        assert _in(s["reached_rate"], s["success_rate"], 1), name
        if s["reached_rate"] > 0:
            assert _in(s["time_to_goal_s"], 0, episode_s), name
        else:
            assert s["time_to_goal_s"] is None, name
        assert _in(s["lidar_utilization"], 0, 1), name
        assert _in(s["path_length_m"], 0, cfg.max_speed_cmd_mps * 2 * episode_s), name
        assert _in(s["mean_speed_mps"], 0, s["max_speed_mps"] + 1e-6), name
        assert _in(s["max_speed_mps"], 0, 10), name
        assert _in(s["min_clearance_worst_m"], -1, s["min_clearance_m"] + 1e-6), name
        assert _in(s["min_clearance_m"], -1, 20), name
        assert _in(s["episode_length_s"], cfg.control_period_s, episode_s + 1e-6), name
        assert _in(s["heading_drift_deg"], 0, s["heading_drift_max_deg"] + 1e-6), name
        assert _in(s["heading_drift_p90_deg"], 0, s["heading_drift_max_deg"] + 1e-6), name
        assert _in(s["heading_drift_max_deg"], 0, 180), name
        # Every failed trial has exactly one class: the shares add up to the failure rate.
        shares = [s[f"failure/{c}_rate"] for c in evaluation.FAILURE_CLASSES]
        assert sum(shares) == pytest.approx(1 - s["success_rate"]), name
        if name == "env1":  # no interior wall: no gap classes
            assert all(s[f"failure/{c}_rate"] == 0 for c in evaluation.FAILURE_CLASSES
                       if "gap" in c and c != "timeout_no_gap"), name


def test_markdown_and_figures(cli_run, capsys):
    table = (cli_run / "results.md").read_text()
    assert table.startswith("| scenario |") and all(f"| {s} |" in table for s in SCENARIOS)
    doc = json.loads((cli_run / "results.json").read_text())
    for name in SCENARIOS:
        for kind in ("trajectories", "lidar", "timeseries"):
            path = cli_run / f"{name}_{kind}.png"
            assert path.is_file() and path.stat().st_size > 5_000, path
        failures = cli_run / f"{name}_failures.png"
        assert failures.is_file() == (doc["scenarios"][name]["success_rate"] < 1), name


@pytest.mark.slow
def test_reproducible_and_seeded(policy_dir):
    policy = checkpoint.load_policy(policy_dir)
    env = NavEnv(policy.env_config)
    a, ra = evaluation.evaluate(policy, ("random",), TRIALS, seed=3, env=env)
    b, rb = evaluation.evaluate(policy, ("random",), TRIALS, seed=3, env=env)
    assert a == b
    np.testing.assert_array_equal(np.asarray(ra["random"].position), np.asarray(rb["random"].position))
    c, rc = evaluation.evaluate(policy, ("random",), TRIALS, seed=4, env=env)
    assert not np.allclose(np.asarray(ra["random"].layouts.goal), np.asarray(rc["random"].layouts.goal))
    # Stochastic actions: reproducible for a seed, and not the mean's flight.
    s1, r1 = evaluation.evaluate(policy, ("6x6",), TRIALS, seed=3, deterministic=False, env=env)
    s2, r2 = evaluation.evaluate(policy, ("6x6",), TRIALS, seed=3, deterministic=False, env=env)
    m, rm = evaluation.evaluate(policy, ("6x6",), TRIALS, seed=3, deterministic=True, env=env)
    np.testing.assert_array_equal(np.asarray(r1["6x6"].position), np.asarray(r2["6x6"].position))
    assert not np.allclose(np.asarray(r1["6x6"].position), np.asarray(rm["6x6"].position))


def test_cli_bad_input(policy_dir, tmp_path, capsys):
    assert evaluate_cli.main(["--policy", str(policy_dir), "--scenarios", "moon"]) == 2
    assert evaluate_cli.main(["--policy", str(policy_dir), "--trials", "0"]) == 2
    assert evaluate_cli.main(["--policy", str(tmp_path / "missing")]) == 2
    assert evaluate_cli.main(["--policy", str(policy_dir), "--collision-prevention", "near"]) == 2
    err = capsys.readouterr().err
    assert err.count("error:") == 4 and len(err.strip().splitlines()) == 4
    assert "--collision-prevention must be 'off', DIST_M or DIST_M:DELAY_S" in err


@pytest.mark.slow
def test_cli_flies_through_collision_prevention(policy_dir, tmp_path):
    """--collision-prevention puts the LiDAR velocity limiter under a policy or a planner and
    records it in results.json; 'off' removes it again."""
    out = tmp_path / "cp"
    assert evaluate_cli.main(["--policy", str(policy_dir), "--scenarios", "6x6", "--trials", "2",
                          "--collision-prevention", "0.3", "--out", str(out), "--no-figures"]) == 0
    doc = json.loads((out / "results.json").read_text())
    assert doc["collision_prevention"]["dist_m"] == 0.3
    out = tmp_path / "lidar"
    assert evaluate_cli.main(["--planner", "lidar", "--backend", "rigid", "--scenarios", "env2",
                          "--trials", "1", "--collision-prevention", "0.3", "--out", str(out),
                          "--no-figures"]) == 0
    assert json.loads((out / "results.json").read_text())["collision_prevention"]["dist_m"] == 0.3
    out = tmp_path / "off"
    assert evaluate_cli.main(["--policy", str(policy_dir), "--scenarios", "6x6", "--trials", "2",
                          "--collision-prevention", "off", "--out", str(out), "--no-figures"]) == 0
    assert json.loads((out / "results.json").read_text())["collision_prevention"]["dist_m"] < 0


@pytest.mark.slow
def test_cli_flies_the_other_frame(policy_dir, tmp_path, capsys):
    """--obs-frame flies a (world-frame) policy or a planner in the heading frame, and says so;
    the privileged planner, which steers on the world map, refuses it in one line."""
    out = tmp_path / "heading"
    assert evaluate_cli.main(["--policy", str(policy_dir), "--scenarios", "6x6", "--trials", "2",
                          "--obs-frame", "heading", "--perturb", "yaw_offset_deg=20",
                          "--out", str(out), "--no-figures"]) == 0
    doc = json.loads((out / "results.json").read_text())
    assert doc["obs_frame"] == "heading" and doc["scenarios"]["6x6"]["trials"] == 2
    assert doc["perturbation"]["yaw_offset_deg"] == [20.0, 20.0]
    out = tmp_path / "lidar"
    assert evaluate_cli.main(["--planner", "lidar", "--backend", "rigid", "--scenarios", "env2",
                          "--trials", "1", "--obs-frame", "heading", "--out", str(out),
                          "--no-figures"]) == 0
    assert json.loads((out / "results.json").read_text())["obs_frame"] == "heading"
    capsys.readouterr()
    assert evaluate_cli.main(["--planner", "privileged", "--obs-frame", "heading"]) == 2
    assert evaluate_cli.main(["--policy", str(policy_dir), "--obs-frame", "body"]) == 2
    err = capsys.readouterr().err
    assert "error: the privileged planner commands world-frame velocities" in err


@pytest.mark.slow
def test_render_cli(policy_dir, tmp_path, capsys):
    out = tmp_path / "flight.png"
    code = render.main(["--policy", str(policy_dir), "--scenario", "env1", "--out", str(out),
                        "--renderer", "matplotlib"])
    assert code == 0 and out.is_file() and out.stat().st_size > 5_000
    assert "wrote" in capsys.readouterr().out


# ------------------------------------------------------------------------ failure classes


def _layout(name, **changes):
    lay = jax.tree_util.tree_map(lambda a: a[0], evaluation.scenario_layouts(name, 1, 0, ArenaConfig()))
    return lay.replace(**{k: jax.numpy.asarray(v, getattr(lay, k).dtype) for k, v in changes.items()})


def _hand_built(cases, steps=40):
    """A Rollout of hand-built flights: each case (layout, waypoints (k, 2), outcome names),
    flown along the waypoints at constant speed; the last position is where it ends."""
    layouts = jax.tree_util.tree_map(lambda *xs: np.stack(xs), *[c[0] for c in cases])
    position = np.ones((steps, len(cases), 3))
    for n, (_, waypoints, _) in enumerate(cases):
        w = np.asarray(waypoints, float)
        seg = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(w, axis=0), axis=-1))])
        s = np.linspace(0, seg[-1], steps + 1)[1:]
        position[:, n, 0] = np.interp(s, seg, w[:, 0])
        position[:, n, 1] = np.interp(s, seg, w[:, 1])
    outcome = {k: np.array([float(k in c[2]) for c in cases])
               for k in ("success", "collision", "timeout", "reached")}
    return evaluation.Rollout(layouts=layouts, position=position,
                            velocity=np.zeros_like(position), alive=np.ones((steps, len(cases)), bool),
                            ranges=np.zeros((steps, 417)), outcome=outcome)


@pytest.mark.slow
def test_failure_classes_of_hand_built_flights():
    env2 = _layout("env2")  # room 6 x 6, interior wall x = 0.5 (0.2 thick), gap y -0.5..1.0
    env1 = _layout("env1")  # no interior wall; cylinders r 0.3 at (0.25, 0), (0.25, 0.6)
    big = _layout("12x12", start=[-5.0, -4.0])  # gap (1.0, 0.5..2.0), its center 8 m away
    occluded = env2.replace(  # a cylinder on the line of sight from the start to the gap center
        cyl_center=env2.cyl_center.at[0].set(jax.numpy.array([-0.5, -0.375])),
        cyl_radius=env2.cyl_radius.at[0].set(0.3), cyl_valid=env2.cyl_valid.at[0].set(True))
    start = [-1.5, -1.0]
    cases = {
        "success": (env2, [start, [0.5, 0.25], [2.5, 0.0]], ("success", "reached")),
        # the footprint touches the wall 0.2 m beside the gap's upper end (0.5, 1.0)
        "collision_gap_end": (env2, [start, [0.17, 1.2]], ("collision",)),
        "collision_wall": (env2, [start, [0.17, 2.6]], ("collision",)),
        "collision_enclosure": (env2, [start, [-2.8, -1.0]], ("collision",)),
        "collision_cylinder": (env1, [[-2.0, 0.0], [-0.27, 0.0]], ("collision",)),
        "collision_bounds": (env2, [start, [-1.0, -1.0]], ("collision",)),  # (altitude, below)
        "timeout_gap_unseen": (big, [[-5.0, -4.0], [-4.8, -4.1]], ("timeout",)),
        "occluded": (occluded, [start, [-1.55, -1.02]], ("timeout",)),
        "timeout_before_gap": (env2, [start, [-1.2, -0.9]], ("timeout",)),
        "timeout_after_gap": (env2, [start, [0.0, 0.25], [1.0, 0.25], [1.2, -2.0]], ("timeout",)),
        "timeout_no_gap": (env1, [[-2.0, 0.0], [-1.0, -1.5]], ("timeout",)),
        "reached_then_left": (env2, [start, [0.5, 0.25], [2.5, 0.0], [1.2, -2.0]],
                              ("timeout", "reached")),
        "collision_after_reach": (env2, [start, [0.5, 0.25], [2.5, 0.0], [2.8, 2.75]],
                                  ("collision", "reached")),
    }
    rollout = _hand_built(list(cases.values()))
    rollout.position[-1, 5, 2] = 0.1  # "collision_bounds": it dropped below min_altitude_m
    got = np.asarray(evaluation.failure_classes(rollout, preset("tiny").env))
    names = ["success" if c < 0 else evaluation.FAILURE_CLASSES[c] for c in got]
    want = [n if n in evaluation.FAILURE_CLASSES or n == "success" else None for n in cases]
    want[list(cases).index("occluded")] = "timeout_gap_unseen"
    want[list(cases).index("collision_after_reach")] = "collision_enclosure"
    assert names == want

    # Facing away from the gap 2 m behind: in the blind rear sector, so never seen.
    facing_back = env2.replace(start=jax.numpy.array([-1.5, 0.25]), start_yaw=jax.numpy.array(np.pi))
    yaw0 = env2.replace(start=jax.numpy.array([-1.5, 0.25]))
    rollout = _hand_built([(facing_back, [[-1.5, 0.25], [-1.6, 0.25]], ("timeout",)),
                           (yaw0, [[-1.5, 0.25], [-1.6, 0.25]], ("timeout",))])
    got = np.asarray(evaluation.failure_classes(rollout))
    assert [evaluation.FAILURE_CLASSES[c] for c in got] == ["timeout_gap_unseen", "timeout_before_gap"]


def test_unseen_collisions_by_the_bearing_of_the_contact(fresh_seed):
    """A collision is unseen when the contact point lies in the LiDAR's rear blind sector (more
    than 135 degrees off the heading), by the recorded heading when the Rollout has one."""
    env1 = _layout("env1")  # cylinders r 0.3 at (0.25, 0), (0.25, 0.6); start heading 0 (+x)
    cases = [
        (env1, [[-2.0, 0.0], [-0.27, 0.0]], ("collision",)),  # the contact due +x of the vehicle
        (env1, [[2.0, 0.0], [0.77, 0.0]], ("collision",)),  # backing into it: the contact due -x
        (env1, [[2.0, 0.0], [1.5, -1.5]], ("timeout",)),  # no collision, never unseen
    ]
    rollout = _hand_built(cases)
    assert np.asarray(evaluation.classify(rollout)[1]).tolist() == [False, True, False]
    # Fresh random headings, recorded: unseen iff the contact's bearing off the heading > 135 deg.
    for heading in np.random.default_rng(fresh_seed).uniform(-np.pi, np.pi, 8):
        turned = rollout.replace(yaw=np.full(rollout.alive.shape, heading, np.float32))
        off = np.abs(np.angle(np.exp(1j * (np.array([0.0, np.pi]) - heading))))
        want = (off > np.deg2rad(135.0)).tolist() + [False]
        assert np.asarray(evaluation.classify(turned)[1]).tolist() == want, np.rad2deg(heading)
    # Either side of the fan's edge for the backing case (its contact at 180 deg): 44 / 46 deg.
    for deg, want in ((44.0, True), (46.0, False)):
        turned = rollout.replace(yaw=np.full(rollout.alive.shape, np.deg2rad(deg), np.float32))
        assert bool(np.asarray(evaluation.classify(turned)[1])[1]) is want


@pytest.mark.slow
def test_heading_drift_against_the_recorded_headings(policy_dir, fresh_seed):
    """Each trial's max_heading_drift_deg is the largest wrapped turn of its recorded heading
    away from its start heading (random start headings), over its own steps only."""
    policy = checkpoint.load_policy(policy_dir)
    env = NavEnv(policy.env_config)
    layouts = evaluation.scenario_layouts("random", 8, fresh_seed % 1000, env.config.arena)
    rng = np.random.default_rng(fresh_seed)
    layouts = layouts.replace(start_yaw=jax.numpy.asarray(rng.uniform(-np.pi, np.pi, 8), np.float32))
    rollout = evaluation.run_trials(policy, env, layouts, seed=1, deterministic=False)
    yaw, alive = np.asarray(rollout.yaw, np.float64), np.asarray(rollout.alive)
    start = np.asarray(layouts.start_yaw, np.float64)
    turn = np.degrees(np.abs(np.angle(np.exp(1j * (yaw - start)))))
    want = np.where(alive, turn, 0.0).max(axis=0)
    np.testing.assert_allclose(np.asarray(rollout.outcome["max_heading_drift_deg"]), want,
                               rtol=1e-4, atol=1e-3)
    assert (want > 0).all()
    hand = evaluation.heading_drift_deg(np.array([[0.1, 3.1], [-0.3, -3.1], [2.0, 3.12]], np.float32),
                                      np.array([[1, 1], [1, 1], [0, 1]], bool),
                                      np.array([0.0, 3.1], np.float32))
    np.testing.assert_allclose(np.asarray(hand), np.degrees([0.3, 2 * np.pi - 6.2]), rtol=1e-4)


def test_failure_shares_in_summaries():
    rollout = _hand_built([(_layout("env2"), [[-1.5, -1.0], [0.17, 1.2]], ("collision",))] * 3
                          + [(_layout("env2"), [[-1.5, -1.0], [-1.2, -0.9]], ("timeout",))])
    outcome = {**rollout.outcome, "failure_class": evaluation.failure_classes(rollout)}
    for k in ("return", "length", "time_to_goal_s", "path_length_m", "mean_speed_mps",
              "max_speed_mps", "min_clearance_m", "lidar_utilization"):
        outcome[k] = np.zeros(4)
    outcome["collision_unseen"] = np.array([1.0, 0.0, 0.0, 0.0])
    s = evaluation.summarize(outcome)
    assert s["failure/collision_gap_end_rate"] == 0.75 and s["failure/timeout_before_gap_rate"] == 0.25
    assert s["collision_unseen_rate"] == 0.25
    assert s["collision_unseen_ci95"] == pytest.approx(evaluation.wilson_interval(1, 4))
    lo, hi = s["failure/collision_gap_end_ci95"]
    assert (lo, hi) == pytest.approx(evaluation.wilson_interval(3, 4))
    table = evaluation.markdown_table({"env2": s})
    assert "| scenario | failed | collision gap end | timeout before gap |" in table
    assert "Unseen collisions: env2 25.0 % [" in table and "(33 % of its collisions)" in table


@pytest.mark.slow
def test_actor_params_are_a_jit_argument(policy_dir):
    """An Actor given `params=` (a foreign trainer's weights, as experiments.brax_baseline
    passes brax's) flies exactly what the same weights fly as a Policy, and new weights reuse
    the compiled rollout."""
    import dataclasses

    policy = checkpoint.load_policy(policy_dir)
    env = NavEnv(policy.env_config)
    layouts = evaluation.scenario_layouts("random", TRIALS, 5, env.config.arena)

    @dataclasses.dataclass(frozen=True)
    class Foreign:
        networks: object

        def init(self, params, layouts, obs):
            return ()

        def act(self, params, carry, obs, info, key):
            return self.networks.act(params, obs, key, True), carry

    actor = Foreign(policy.networks)
    a = evaluation.run_trials(actor, env, layouts, seed=2, params=policy.params)
    b = evaluation.run_trials(policy, env, layouts, seed=2)
    np.testing.assert_array_equal(np.asarray(a.position), np.asarray(b.position))
    other = jax.tree.map(lambda x: x * 0.5, policy.params)
    c = evaluation.run_trials(actor, env, layouts, seed=2, params=other)
    assert not np.allclose(np.asarray(a.position), np.asarray(c.position))
    assert trials._rollout_fn(env, actor)._cache_size() == 1
