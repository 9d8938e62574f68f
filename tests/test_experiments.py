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
from mjxnav import evaluation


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
    assert (lo, hi) == pytest.approx(evaluation.wilson_interval(6, 30))
    t_lo, t_hi = agg["success_ci95_seeds"]
    assert t_lo == 0.0 and 0.2 < t_hi < 1.0  # a t interval with 2 degrees of freedom is wide
    assert agg["time_to_goal_s"] == 2.0 and agg["time_to_goal_s_seeds"] == [2.0, 2.0, None]
    assert common.aggregate([summary(0.3, 0.1)])["success_ci95_seeds"] is None


@pytest.mark.slow
def test_reference_flight_reproduces_figure8_ordering():
    """The scripted start -> gap -> goal flight, with the small budget's 800-step episodes,
    reaches the goal without collision, and its utilization falls with the arena's size as in
    the paper's Figure 8 (about 100 %, 70-90 %, about 50 %)."""
    env = common.evaluation_env(common.train_config(common.BUDGETS["small"], "6x6").env)
    stats = {}
    for arena in ("6x6", "9x9", "12x12"):
        layouts = evaluation.scenario_layouts(arena, 3, 0, env.config.arena)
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


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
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
    assert (gpu.env.scenario, base.env.scenario) == ("random:1,random-dense:1", "random")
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


@pytest.fixture(scope="module")
def sweep_folder(tmp_path_factory):
    """A finished `python -m mjxnav.sweep` of two seeds in 6x6 (tiny), as the GPU runs of the
    full budget are saved: config.json, curves.json (with periodic evaluations), members/."""
    from mjxnav.cli import sweep

    root = tmp_path_factory.mktemp("sweeps")
    out = root / "6x6"
    argv = ["--preset", "tiny", "--seeds", "0,1", "--env.scenario", "6x6", "--eval-trials", "2",
            "--eval-every-chunks", "1", "--eval-scenario", "random", "--ppo.total-timesteps", "1024",
            "--out", str(out)]
    assert sweep.main(argv) == 0
    return root


@pytest.mark.slow
def test_sweep_folders_load_as_experiment_policies(sweep_folder):
    """`load_policies` reads a sweep folder's members by seed; `sweep_history` gives its curves
    in `Sweep.history`'s layout, the periodic held-out evaluations included."""
    found = common.load_policies(sweep_folder, "6x6", [1, 0, 7])
    assert [seed for seed, _ in found] == [1, 0]
    assert all(p.env_config.scenario == "6x6" for _, p in found)
    curves = json.loads((sweep_folder / "6x6" / "curves.json").read_text())
    hist = common.sweep_history(sweep_folder, "6x6", [1])
    assert hist["env_steps"] == curves["env_steps"]
    col = curves["members"].index("seed1")
    assert [row[0] for row in hist["episode/success"]] == [row[col] for row in curves["train"]["episode/success"]]
    assert len(hist["eval"]["success"]) == len(curves["eval"]["env_steps"]) and len(hist["eval"]["success"][0]) == 1
    assert common.sweep_history(sweep_folder, "9x9", [0]) is None
    timing = common.sweep_timing(sweep_folder, "6x6")
    assert timing["timing"]["env_steps_per_member"] >= 1024 and timing["device"]["backend"]


def test_wall_size_ablation_evaluates_sweep_folders(sweep_folder, tmp_path):
    doc = wall_size_ablation.run("tiny", seeds=(0, 1), out_dir=tmp_path, arenas=("6x6",), trials=2,
                                 random_trials=3, policies_dir=sweep_folder, figures=False)
    assert doc["random_trials"] == 3 and doc["policies_loaded_from"] == str(sweep_folder)
    assert doc["results"]["6x6"]["random"]["trials_per_seed"] == 3
    assert doc["results"]["6x6"]["9x9"]["trials_per_seed"] == 2
    training = doc["training"]["6x6"]
    assert training["trained_by"]["folder"] == "6x6" and "eval" in training["history"]
    assert training["env_steps_per_seed"] >= 1024


def test_budget_on_another_backend():
    full = common.get_budget("full", "rigid")
    assert full.config().env.backend == "rigid" and full.describe()["backend"] == "rigid"
    assert common.train_config(full, "9x9").env.backend == "rigid"
    assert common.get_budget("full", "mjx") is common.BUDGETS["full"]
    with pytest.raises(ValueError, match="--backend"):
        common.get_budget("full", "warp")


def test_spearman_and_permutation_p_against_hand_computation(fresh_seed):
    from experiments import utilization_claim as uc

    rng = np.random.default_rng(fresh_seed)
    x = rng.normal(size=9)
    assert uc.spearman(x, 2 * x + 1) == pytest.approx(1.0)
    assert uc.spearman(x, -x ** 3) == pytest.approx(-1.0)
    # With distinct values: 1 - 6 sum d^2 / (n (n^2 - 1)).
    y = rng.normal(size=9)
    d = np.argsort(np.argsort(x)) - np.argsort(np.argsort(y))
    assert uc.spearman(x, y) == pytest.approx(1 - 6 * np.sum(d ** 2) / (9 * 80))
    # Ties share their mean rank: ranks of [1, 2, 2, 3] are [0, 1.5, 1.5, 3].
    assert uc._ranks(np.array([1.0, 2.0, 2.0, 3.0])).tolist() == [0, 1.5, 1.5, 3]
    # Four points in order: 2 of the 24 pairings reach |rho| = 1, so p -> 1/12.
    assert uc.permutation_p([1, 2, 3, 4], [1, 2, 3, 4], draws=20_000) == pytest.approx(1 / 12, abs=0.01)
    assert np.isnan(uc.permutation_p([1, 2, 3], [5, 5, 5]))


def _ablation_doc(success: dict, utilization: dict, seeds=(0, 1, 2), trials=1000):
    results, training = {}, {}
    for arena in success:
        s = success[arena]
        random = {"success_rate": float(np.mean(s)), "success_rate_seeds": list(s), "seeds": len(s),
                  "trials_per_seed": trials,
                  "success_ci95": list(evaluation.wilson_interval(round(np.mean(s) * trials * len(s)), trials * len(s)))}
        results[arena] = {"random": random, arena: {"lidar_utilization_seeds": list(utilization[arena])}}
        u = np.asarray(utilization[arena], float)
        # Two chunks with different episode counts: the weighted mean per seed is u.
        training[arena] = {"history": {"env_steps": [1, 2], "episode/lidar_utilization": [list(u - 0.1), list(u + 0.05)],
                                       "episode/count": [[1] * len(s), [2] * len(s)]}}
    return {"train_arenas": list(success), "seeds": list(seeds), "results": results, "training": training,
            "budget": {"name": "full"}, "trials": 100, "random_trials": trials}


def test_utilization_claim_verdicts():
    from experiments import utilization_claim as uc

    util = {"6x6": (0.95, 0.96, 0.97), "9x9": (0.75, 0.76, 0.77), "12x12": (0.50, 0.52, 0.54)}
    paper_like = uc.analyse(_ablation_doc({"6x6": (0.65, 0.66, 0.64), "9x9": (0.33, 0.35, 0.31),
                                           "12x12": (0.11, 0.12, 0.10)}, util))
    rows = paper_like["policies"]
    assert [r["train_utilization"] for r in rows[:3]] == pytest.approx([0.95, 0.96, 0.97])
    assert paper_like["correlation_all"]["spearman_rho"] > 0.8 and paper_like["correlation_all"]["p_value"] < 0.05
    assert paper_like["verdict_all"] == "supported"
    assert all(p["as_claimed"] for p in paper_like["ordering"])
    reversed_ = uc.analyse(_ablation_doc({"6x6": (0.07, 0.08, 0.06), "9x9": (0.28, 0.30, 0.26),
                                          "12x12": (0.44, 0.45, 0.43)}, util))
    assert reversed_["verdict_all"] == "contradicted"
    assert all(p["against_claim"] for p in reversed_["ordering"])
    flat = uc.analyse(_ablation_doc({"6x6": (0.30, 0.32, 0.28), "9x9": (0.31, 0.29, 0.30),
                                     "12x12": (0.30, 0.31, 0.29)}, util))
    assert flat["verdict_all"] == "not resolved"


def test_utilization_claim_cli(tmp_path, capsys):
    from experiments import utilization_claim as uc

    assert uc.main(["--ablation", str(tmp_path)]) == 2
    assert "no results.json" in capsys.readouterr().err
    doc = _ablation_doc({"6x6": (0.1, 0.2, 0.3), "open": (0.0, 0.01, 0.02)},
                        {"6x6": (0.9, 0.9, 0.9), "open": (0.2, 0.2, 0.2)})
    (tmp_path / "results.json").write_text(json.dumps(doc))
    assert uc.main(["--ablation", str(tmp_path), "--out", str(tmp_path / "claim")]) == 0
    saved = json.loads((tmp_path / "claim" / "results.json").read_text())
    assert saved["analysis"]["correlation_enclosed"]["policies"] == 3
    assert (tmp_path / "claim" / "claim.png").stat().st_size > 5_000
    assert "Spearman" in (tmp_path / "claim" / "results.md").read_text()


@pytest.mark.parametrize("module,argv,needle", [
    ("recipe", ["--num-envs", "0", "--out", "x"], "--num-envs must be a whole number"),
    ("recipe", ["--seeds", "-1", "--out", "x"], "--seeds"),
    ("robustness", ["--policy", "policies/cpu", "--trials", "0", "--out", "x"], "--trials must be"),
    ("robustness", ["--policy", "policies/cpu", "--seed", "-1", "--out", "x"], "--seed must be"),
    ("heading_frame", ["--policy", "policies/cpu", "--seed", "99999999999", "--out", "x"],
     "--seed must be"),
    ("collision_approach", ["--policy", "policies/cpu", "--seed", "-3", "--out", "x"], "--seed must be"),
    ("wall_size_ablation", ["--seeds", "4294967296"], "--seeds must list distinct integers"),
    ("brax_baseline", ["--num-envs", "0", "--out", "x"], "--num-envs must be a whole number"),
])
def test_out_of_range_counts_and_seeds_get_one_line(module, argv, needle, tmp_path, capsys,
                                                    monkeypatch):
    """Seeds and counts out of range in the experiments' command lines: one line, status 2,
    nothing written."""
    import importlib

    monkeypatch.chdir(tmp_path)
    (tmp_path / "policies").symlink_to(Path(__file__).resolve().parents[1] / "policies")
    code = importlib.import_module(f"experiments.{module}").main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "x").exists()
