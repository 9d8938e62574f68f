"""The experiments package: budgets, aggregation, the scripted reference flight, and each
experiment end to end on the tiny budget (its JSON records budget, seeds, machine, versions)."""

import json
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

# `experiments` is a folder of the repository, not an installed package: plain `pytest` (unlike
# `python -m pytest`) does not put the repository root on sys.path.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments import common, lidar_utilization, randomized_policy, wall_size_ablation  # noqa: E402
from mjxnav import evaluate  # noqa: E402


def test_budgets_build_valid_configs():
    for budget in common.BUDGETS.values():
        for arena in ("6x6", "open", "random"):
            cfg = common.train_config(budget, arena, seed=3)
            base = budget.config()
            assert cfg.env.scenario == arena and cfg.seed == 3 and cfg.env.backend == base.env.backend
            assert cfg.ppo.num_envs == base.ppo.num_envs
            assert cfg.ppo.total_timesteps == base.ppo.total_timesteps
    assert common.BUDGETS["full"].config().ppo.total_timesteps == 200_000_000  # Table 1
    small = common.train_config(common.BUDGETS["small"], "6x6")
    assert small.env.episode_steps == 800 and small.env.lidar.num_beams == 417
    with pytest.raises(ValueError, match="--budget"):
        common.get_budget("huge")


def test_parse_seeds():
    assert common.parse_seeds("0,1, 2") == [0, 1, 2]
    for bad in ("", "a", "1,1", "-1"):
        with pytest.raises(ValueError):
            common.parse_seeds(bad)


def test_aggregate_pools_seeds():
    def summary(success, collision, trials=10):
        return {"trials": trials, "success_rate": success, "collision_rate": collision,
                "timeout_rate": 1 - success - collision, "reached_rate": success,
                "lidar_utilization": 0.5, "time_to_goal_s": None if success == 0 else 2.0,
                "path_length_m": 3.0, "mean_speed_mps": 1.0, "max_speed_mps": 2.0,
                "min_clearance_m": 0.3, "return": 1.0}

    agg = common.aggregate([summary(0.2, 0.1), summary(0.4, 0.0), summary(0.0, 0.5)])
    assert agg["success_rate"] == pytest.approx(0.2)
    assert agg["success_rate_seeds"] == [0.2, 0.4, 0.0]
    lo, hi = agg["success_ci95"]
    assert (lo, hi) == pytest.approx(evaluate.wilson_interval(6, 30))
    t_lo, t_hi = agg["success_ci95_seeds"]
    assert t_lo == 0.0 and 0.2 < t_hi < 1.0  # a t interval with 2 degrees of freedom is wide
    assert agg["time_to_goal_s"] == 2.0 and agg["time_to_goal_s_seeds"] == [2.0, 2.0, None]
    assert common.aggregate([summary(0.3, 0.1)])["success_ci95_seeds"] is None


def test_reference_flight_reproduces_figure8_ordering():
    """The scripted start -> gap -> goal flight, with the small budget's 800-step episodes,
    reaches the goal without collision, and its utilization falls with the arena's size as in
    the paper's Figure 8 (about 100 %, 70-90 %, about 50 %)."""
    env = common.evaluation_env(common.train_config(common.BUDGETS["small"], "6x6").env)
    stats = {}
    for arena in ("6x6", "9x9", "12x12"):
        layouts = evaluate.scenario_layouts(arena, 3, 0, env.config.arena)
        flights = lidar_utilization.fly(env, layouts, "scripted", jax.random.PRNGKey(0))
        stats[arena] = lidar_utilization.flight_statistics(flights)
        assert stats[arena]["reached_rate"] == 1.0 and stats[arena]["collision_rate"] == 0.0, arena
    assert stats["6x6"]["approach_mean"] > 0.9
    assert 0.65 < stats["9x9"]["approach_mean"] < 0.9
    assert 0.4 < stats["12x12"]["approach_mean"] < 0.7


@pytest.fixture(scope="module")
def ablation(tmp_path_factory):
    out = tmp_path_factory.mktemp("ablation")
    doc = wall_size_ablation.run("tiny", seeds=(0, 1), out_dir=out, arenas=("6x6",), trials=2)
    return out, doc


def _check_record(doc, budget="tiny"):
    assert doc["budget"]["name"] == budget
    assert {"backend", "device_kind", "cpu_count", "host"} <= set(doc["machine"])
    assert {"jax", "mujoco", "flax"} <= set(doc["versions"])
    assert doc["wall_s"] > 0


def test_wall_size_ablation_outputs(ablation):
    out, doc = ablation
    saved = json.loads((out / "results.json").read_text())
    _check_record(saved)
    assert saved["seeds"] == [0, 1] and saved["trials"] == 2
    cell = saved["results"]["6x6"]["random"]
    assert 0 <= cell["success_rate"] <= 1 and len(cell["success_rate_seeds"]) == 2
    assert len(cell["per_seed"]) == 2 and cell["per_seed"][0]["trials"] == 2
    assert set(saved["results"]["6x6"]) == set(wall_size_ablation.EVAL_SCENARIOS)
    training = saved["training"]["6x6"]
    assert training["config"]["ppo"]["num_envs"] == 16 and training["env_steps_per_seed"] >= 512
    assert len(training["history"]["episode/success"][0]) == 2  # per chunk, per seed
    md = (out / "results.md").read_text()
    assert "65 %" in md and "not a reproduction" in md
    for name in ("success.png", "transfer.png", "training.png", "trajectories_6x6.png"):
        assert (out / name).stat().st_size > 5_000, name
    paths = np.load(out / "paths.npz")
    assert paths["6x6/random/xy"].shape[1:] == (2, 2)
    for seed in (0, 1):
        assert (out / "runs" / f"6x6-seed{seed}" / "policy.json").is_file()


def test_lidar_utilization_with_saved_policies(ablation, tmp_path):
    out, _ = ablation
    doc = lidar_utilization.run("tiny", seeds=(0,), out_dir=tmp_path, policies_dir=out / "runs",
                                arenas=("6x6",), trials=2)
    _check_record(json.loads((tmp_path / "results.json").read_text()))
    e = doc["results"]["6x6"]
    assert 0 < e["reference"]["approach_mean"] <= 1
    assert e["policy"]["source"].startswith("loaded") and 0 < e["policy"]["approach_mean"] <= 1
    assert "about 100 %" in (tmp_path / "results.md").read_text()
    assert (tmp_path / "utilization.png").is_file() and (tmp_path / "traces.png").is_file()


def test_randomized_policy_outputs(ablation, tmp_path):
    """Evaluation and outputs on a loaded policy (training itself is what the ablation ran)."""
    out, _ = ablation
    randomized_policy.run("tiny", seeds=(0,), out_dir=tmp_path, trials=2,
                          policies_dir=out / "runs" / "6x6-seed0")
    saved = json.loads((tmp_path / "results.json").read_text())
    _check_record(saved)
    assert saved["policies_loaded_from"].endswith("6x6-seed0")
    assert set(saved["results"]["table3_exact"]) == {"env1", "env2", "env3", "env4"}
    for e in saved["results"]["table3_exact"].values():
        assert e["outcome_seeds"][0] in ("success", "collision", "timeout")
    assert 0 <= saved["results"]["random"]["success_rate"] <= 1
    assert "Policies loaded from" in (tmp_path / "results.md").read_text()
    for name in ("table3_trajectories.png", "table3_position.png", "table3_velocity.png",
                 "random_trajectories.png"):
        assert (tmp_path / name).stat().st_size > 5_000, name


def test_cli_bad_input(capsys):
    assert wall_size_ablation.main(["--budget", "huge"]) == 2
    assert wall_size_ablation.main(["--arenas", "moon"]) == 2
    assert lidar_utilization.main(["--policies", "/nonexistent"]) == 2
    assert randomized_policy.main(["--seeds", "x"]) == 2
    assert capsys.readouterr().err.count("error:") == 4


def test_recipe_variants_build_on_the_base_with_the_levers_off(capsys):
    """experiments.recipe compares against the gpu preset with its recipe's levers off, so its
    `base` stays what the committed comparisons measured; each variant adds only its overrides."""
    from experiments import recipe
    from mjxnav.config import preset, validate

    base = recipe.base_config("rigid", 64, 1_000_000, 4, 10)
    gpu = preset("gpu")
    assert gpu.env.reward.distance_mode == "path" and gpu.ppo.privileged_critic
    assert (base.env.reward.distance_mode, base.env.reward.k_clear, base.env.reward.clear_lookahead_s,
            base.env.goal_scale_m, base.ppo.privileged_critic, base.ppo.lidar_encoder) == (
        "signed", 0.0, 0.0, 15.0, False, "mlp")
    assert (gpu.env.reward.k_clear, gpu.env.reward.clear_lookahead_s) == (-0.3, 0.3)
    assert gpu.ppo.lidar_encoder == "minpool" and gpu.ppo.hidden_sizes == (256, 256)
    assert base.ppo.hidden_sizes == (64, 64)
    assert (base.env.backend, base.ppo.num_envs, base.ppo.learning_rate, base.eval_trials) == (
        "rigid", 64, 1e-3, 10)
    path_priv = validate(recipe.apply(base, recipe.VARIANTS["path_priv"]))
    assert path_priv.env.reward.distance_mode == "path" and path_priv.ppo.privileged_critic
    assert path_priv.env.goal_scale_m == 15.0 and path_priv.env.reward.k_clear == 0.0
    assert recipe.main(["--variants", "base,nonsense", "--out", "x"]) == 2
    assert "--variants must name some of base," in capsys.readouterr().err
