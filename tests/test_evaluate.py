"""`python -m mjxnav.evaluate` end to end on a tiny trained policy: metric ranges, JSON shape,
figures, reproducibility, bad input; and `python -m mjxnav.render` on the same policy."""

import json
import math

import jax
import numpy as np
import pytest

from mjxnav import checkpoint, evaluate, ppo, render
from mjxnav.config import preset
from mjxnav.env import NavEnv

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
    code = evaluate.main(["--policy", str(policy_dir), "--scenarios", ",".join(SCENARIOS),
                          "--trials", str(TRIALS), "--seed", "7", "--out", str(out)])
    assert code == 0
    return out


def _in(x, lo, hi):
    return x is not None and math.isfinite(x) and lo <= x <= hi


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


def test_markdown_and_figures(cli_run, capsys):
    table = (cli_run / "results.md").read_text()
    assert table.startswith("| scenario |") and all(f"| {s} |" in table for s in SCENARIOS)
    for name in SCENARIOS:
        for kind in ("trajectories", "lidar", "timeseries"):
            path = cli_run / f"{name}_{kind}.png"
            assert path.is_file() and path.stat().st_size > 5_000, path


def test_reproducible_and_seeded(policy_dir):
    policy = checkpoint.load_policy(policy_dir)
    env = NavEnv(policy.env_config)
    a, ra = evaluate.evaluate(policy, ("random",), TRIALS, seed=3, env=env)
    b, rb = evaluate.evaluate(policy, ("random",), TRIALS, seed=3, env=env)
    assert a == b
    np.testing.assert_array_equal(np.asarray(ra["random"].position), np.asarray(rb["random"].position))
    c, rc = evaluate.evaluate(policy, ("random",), TRIALS, seed=4, env=env)
    assert not np.allclose(np.asarray(ra["random"].layouts.goal), np.asarray(rc["random"].layouts.goal))
    # Stochastic actions: reproducible for a seed, and not the mean's flight.
    s1, r1 = evaluate.evaluate(policy, ("6x6",), TRIALS, seed=3, deterministic=False, env=env)
    s2, r2 = evaluate.evaluate(policy, ("6x6",), TRIALS, seed=3, deterministic=False, env=env)
    m, rm = evaluate.evaluate(policy, ("6x6",), TRIALS, seed=3, deterministic=True, env=env)
    np.testing.assert_array_equal(np.asarray(r1["6x6"].position), np.asarray(r2["6x6"].position))
    assert not np.allclose(np.asarray(r1["6x6"].position), np.asarray(rm["6x6"].position))


def test_cli_bad_input(policy_dir, tmp_path, capsys):
    assert evaluate.main(["--policy", str(policy_dir), "--scenarios", "moon"]) == 2
    assert evaluate.main(["--policy", str(policy_dir), "--trials", "0"]) == 2
    assert evaluate.main(["--policy", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err
    assert err.count("error:") == 3


def test_render_cli(policy_dir, tmp_path, capsys):
    out = tmp_path / "flight.png"
    code = render.main(["--policy", str(policy_dir), "--scenario", "env1", "--out", str(out),
                        "--renderer", "matplotlib"])
    assert code == 0 and out.is_file() and out.stat().st_size > 5_000
    assert "wrote" in capsys.readouterr().out
