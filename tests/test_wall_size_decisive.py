"""experiments.wall_size_decisive: each arm's config is what its docstring says, the seed-level
tables against hand computation, the batched members' rollout against one policy at a time,
and `train` + `evaluate` end to end on the toy budget."""

import json
import math
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from scipy import stats as scipy_stats

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments import decisive_report, wall_size_decisive as wsd  # noqa: E402
from mjxnav.config import RewardConfig, preset  # noqa: E402


# ------------------------------------------------------------------------------------ arms


@pytest.mark.parametrize("budget", ["full", "toy"])
def test_arm_a_is_the_gpu_recipe_in_the_arena(budget):
    gpu = preset("gpu")
    for arena in wsd.ARMS["A"]:
        cfg = wsd.arm_config("A", arena, budget)
        assert cfg.env.scenario == arena and cfg.env.backend == "rigid"
        assert cfg.env.reward == gpu.env.reward and cfg.env.reward.distance_mode == "path"
        assert cfg.env.reward.k_clear == -0.3 and cfg.env.goal_scale_m == 5.0
        assert cfg.env.max_speed_cmd_mps == 2.0 and cfg.env.lidar.range_m == 5.0
        assert cfg.ppo.privileged_critic and cfg.ppo.lidar_encoder == "minpool"
        assert cfg.ppo.hidden_sizes == (256, 256) and cfg.ppo.action_std == "learned"
        assert (cfg.eval_scenario, cfg.eval_every_chunks) == ("random", 1 if budget == "toy" else 4)
    full = wsd.arm_config("A", "9x9")
    assert full.ppo == gpu.ppo.__class__(**{**gpu.ppo.__dict__, "total_timesteps": 40_000_000})
    assert (full.eval_trials, full.checkpoint_every_chunks, full.iterations_per_chunk) == (500, 4, 10)
    # 4 chunks of 4,096 x 32 x 10 steps: the periodic evaluation every 5.2 M steps.
    assert 4 * full.ppo.num_envs * full.ppo.unroll_length * full.iterations_per_chunk == 5_242_880


@pytest.mark.parametrize("budget", ["full", "toy"])
def test_arm_b_is_the_paper_objective_on_the_gpu_optimizer(budget):
    gpu, paper = preset("gpu"), preset("paper")
    for arena in wsd.ARMS["B"]:
        cfg = wsd.arm_config("B", arena, budget)
        assert cfg.env.scenario == arena and cfg.env.backend == "rigid"
        assert cfg.env.reward == RewardConfig() == paper.env.reward
        assert cfg.env.reward.distance_mode == "approach" and cfg.env.reward.k_clear == 0.0
        assert cfg.env.goal_scale_m == 15.0 and cfg.env.max_speed_cmd_mps == 3.0
        assert not cfg.ppo.privileged_critic and cfg.ppo.lidar_encoder == "mlp"
        assert cfg.ppo.hidden_sizes == (64, 64)
        assert (cfg.ppo.action_std, cfg.ppo.action_variance) == ("fixed", 0.6)
    full = wsd.arm_config("B", "6x6")
    for field in ("num_envs", "unroll_length", "num_minibatches", "num_epochs", "learning_rate",
                  "lr_schedule", "gae_lambda", "max_grad_norm", "clip_epsilon", "gamma"):
        assert getattr(full.ppo, field) == getattr(gpu.ppo, field), field
    assert full.ppo.total_timesteps == 40_000_000
    assert "B" in wsd.SAMPLED_ARMS and "C-B" in wsd.SAMPLED_ARMS and "A" not in wsd.SAMPLED_ARMS


def test_arms_c_and_d():
    for base in ("A", "B"):
        for arena in wsd.TRAIN_ARENAS:
            c, full = wsd.arm_config(f"C-{base}", arena), wsd.arm_config(base, arena)
            assert c.ppo.total_timesteps == 10_000_000
            assert c.env == full.env and c.ppo.__class__(**{**c.ppo.__dict__, "total_timesteps": 40_000_000}) == full.ppo
    assert wsd.ARMS["D"] == ("6x6", "12x12")
    for arena, range_m in (("12x12", 10.0), ("6x6", 2.5)):
        d, a = wsd.arm_config("D", arena), wsd.arm_config("A", arena)
        assert d.env.lidar.range_m == range_m
        assert d.ppo == a.ppo and d.env.reward == a.env.reward and d.env.scenario == arena
    with pytest.raises(ValueError, match="arm D trains in"):
        wsd.arm_config("D", "9x9")
    with pytest.raises(ValueError, match="--arm"):
        wsd.arm_config("E", "6x6")
    with pytest.raises(ValueError, match="--budget"):
        wsd.arm_config("A", "6x6", "huge")


def test_toy_budget_keeps_the_arm():
    for arm, arenas in wsd.ARMS.items():
        for arena in arenas:
            toy, full = wsd.arm_config(arm, arena, "toy"), wsd.arm_config(arm, arena)
            assert toy.ppo.num_envs == 16 and toy.env.episode_steps == 100 and toy.eval_trials == 4
            assert toy.ppo.total_timesteps == (128 if arm.startswith("C") else 512)
            assert toy.env.reward == full.env.reward and toy.env.lidar == full.env.lidar
            for field in ("privileged_critic", "lidar_encoder", "hidden_sizes", "action_std",
                          "action_variance", "lr_schedule"):
                assert getattr(toy.ppo, field) == getattr(full.ppo, field), (arm, field)


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert wsd.main(["train", "--arm", "Z", "--arena", "6x6", "--out", str(tmp_path)]) == 2
    assert wsd.main(["train", "--arm", "D", "--arena", "9x9", "--out", str(tmp_path)]) == 2
    assert wsd.main(["evaluate", "--runs", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("error: ") for line in err)


# ------------------------------------------------------------------------- seed-level tables


def _summary(success, trials=10):
    return {"trials": trials, "success_rate": success, "collision_rate": 1 - success,
            "timeout_rate": 0.0, "reached_rate": success, "lidar_utilization": 0.5,
            "time_to_goal_s": 2.0, "path_length_m": 3.0, "mean_speed_mps": 1.0,
            "max_speed_mps": 2.0, "min_clearance_m": 0.3, "return": 1.0}


def _fake(arm, arena, rates_by_scenario, modes=("mean",)):
    seeds = list(range(len(next(iter(rates_by_scenario.values())))))
    per_seed = [{s: _summary(r[i]) for s, r in rates_by_scenario.items()} for i in seeds]
    ev = {"arm": arm, "arena": arena, "seeds": seeds, "modes": {m: per_seed for m in modes}}
    sweep = {"env_steps_per_member": 40_000_000, "eval_success": [[0.1] * len(seeds), [0.3] * len(seeds)],
             "eval_env_steps": [5, 10], "env_steps": [5, 10], "train_success": [[0.0] * len(seeds)] * 2,
             "eval_trials": 500, "eval_scenario": "random", "device": {"device_kind": "H100"},
             "timing": {"train_s": 60.0, "compile_s": 15.0, "steps_per_s_all_members": 5e6}}
    return ev, sweep


def test_seed_level_tables_against_hand_computation():
    scen = ("rooms-6", "random")
    a = {"rooms-6": [0.2, 0.4, 0.6], "random": [0.5, 0.5, 0.5]}
    b = {"rooms-6": [0.1, 0.1, 0.4], "random": [0.3, 0.5, 0.7]}
    evals, sweeps = {}, {}
    for key, rates in ((("A", "6x6"), a), (("A", "12x12"), b)):
        evals[key], sweeps[key] = _fake(*key, rates)
    doc = decisive_report.build(evals, sweeps, 10, 2024, {"A": ("6x6", "12x12")}, scen, ("rooms-6",))
    p6 = next(p for p in doc["policies"] if p["arena"] == "6x6")
    # Seed level: mean 0.4, sd 0.2, t(0.975, 2) = 4.3027.
    mean, lo, hi = p6["scenarios"]["rooms-6"]["success_seed_t95"]
    half = 4.302653 * 0.2 / math.sqrt(3)
    assert (mean, lo, hi) == pytest.approx((0.4, 0.4 - half, 0.4 + half), abs=1e-5)
    # Pooled: 12 successes of 30 trials, Wilson by hand.
    z, n, p = 1.959964, 30, 12 / 30
    center = (p + z * z / (2 * n)) / (1 + z * z / n)
    w = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    assert p6["scenarios"]["rooms-6"]["success_ci95"] == pytest.approx([center - w, center + w])
    # Welch, 6x6 - 12x12 on rooms-6: d = 0.2, variances 0.04 / 3 and 0.03 / 3.
    d = next(x for x in doc["differences"] if x["kind"] == "size" and x["scenario"] == "rooms-6")
    va, vb = 0.04 / 3, 0.03 / 3
    dof = (va + vb) ** 2 / (va ** 2 / 2 + vb ** 2 / 2)
    half = scipy_stats.t.ppf(0.975, dof) * math.sqrt(va + vb)
    assert d["welch"] == pytest.approx([0.2, 0.2 - half, 0.2 + half])
    assert (d["a"], d["b"], d["a_seeds"], d["b_seeds"]) == ("A 6x6", "A 12x12", a["rooms-6"], b["rooms-6"])
    # Bootstrap: within the extremes of the resampled means, the same for the same inputs.
    assert d["bootstrap"][0] == pytest.approx(0.2)
    assert 0.2 - 0.5 <= d["bootstrap"][1] <= 0.2 <= d["bootstrap"][2] <= 0.6 - 0.1
    # Zero spread: a point interval.
    r = next(x for x in doc["differences"] if x["kind"] == "size" and x["scenario"] == "random")
    assert r["welch"][0] == pytest.approx(0.0)
    md = decisive_report.tables(doc)
    assert f"| A 6x6 | 40.0 [{100 * lo:.1f}, {100 * hi:.1f}]" in md
    assert f"| A 6x6 - A 12x12 | mean | rooms-6 | +20.0 | [{100 * (0.2 - half):.1f}, {100 * (0.2 + half):.1f}]" in md
    assert "| 2 | 60.0 | 50.0 |" in md  # the per-seed table of A 6x6
    assert "Toy budget" not in md


def test_differences_pair_arms(tmp_path):
    rates = {"rooms-6": [0.2, 0.4], "random": [0.1, 0.3]}
    evals, sweeps = {}, {}
    for key in (("A", "6x6"), ("A", "12x12"), ("B", "6x6"), ("B", "12x12"), ("C-A", "6x6"), ("D", "6x6")):
        evals[key], sweeps[key] = _fake(*key, rates, ("mean", "sampled") if key[0] == "B" else ("mean",))
    doc = decisive_report.build(evals, sweeps, 10, 1, wsd.ARMS, tuple(rates), ("rooms-6",))
    kinds = {(d["kind"], d["a"], d["b"], d["mode"]) for d in doc["differences"]}
    assert kinds == {("size", "A 6x6", "A 12x12", "mean"), ("size", "B 6x6", "B 12x12", "mean"),
                     ("size", "B 6x6", "B 12x12", "sampled"), ("mechanism", "D 6x6", "A 6x6", "mean"),
                     ("budget", "A 6x6", "C-A 6x6", "mean")}
    assert [decisive_report.label(p) for p in doc["policies"]][:4] == [
        "A 6x6", "A 12x12", "B 6x6", "B 6x6 (sampled)"]
    paths = decisive_report.write(doc, tmp_path)
    assert {p.name for p in paths} == {"results.json", "results.md", "curves.json", "transfer.png",
                                       "curves.png", "room_size.png"}
    curves = json.loads((tmp_path / "curves.json").read_text())
    assert curves["A 6x6"]["eval_success_mean"] == pytest.approx([0.1, 0.3])


# ------------------------------------------------------------------------------- end to end


@pytest.mark.slow
def test_members_actor_matches_one_policy_at_a_time():
    """All members in one rollout fly what each member flies alone (same layouts)."""
    from mjxnav import evaluation
    from mjxnav.learn.networks import Policy, make_networks
    from mjxnav.task.env import NavEnv

    cfg = wsd.arm_config("B", "6x6", "toy")
    env = NavEnv(cfg.env.__class__(**{**cfg.env.__dict__, "episode_steps": 30}))
    nets = make_networks(env.observation_size, 2, cfg.ppo)
    policies = [Policy(nets, nets.init(jax.random.PRNGKey(s)), env.config, cfg.ppo, f"init {s}")
                for s in (3, 4)]
    batched = wsd.evaluate_members(policies, ("rooms-6",), 3, 7, env=env)
    for policy, got in zip(policies, batched):
        alone, _ = evaluation.evaluate(policy, ("rooms-6",), 3, 7, env=env)
        for k in ("success_rate", "collision_rate", "timeout_rate", "path_length_m", "return"):
            assert got["rooms-6"][k] == pytest.approx(alone["rooms-6"][k], rel=1e-5, abs=1e-6), k


@pytest.mark.slow
def test_train_and_evaluate_toy(tmp_path):
    runs, out = tmp_path / "runs", tmp_path / "out"
    for arena in ("6x6", "12x12"):
        assert wsd.main(["train", "--arm", "A", "--arena", arena, "--seeds", "0,1", "--out", str(runs),
                         "--budget", "toy"]) == 0
    folder = runs / "A" / "6x6"
    assert (folder / "results.json").is_file() and (folder / "members" / "seed1" / "policy.json").is_file()
    saved = json.loads((folder / "config.json").read_text())
    assert saved["config"]["ppo"]["privileged_critic"] and saved["config"]["env"]["scenario"] == "6x6"
    # Again: finished, skipped; other seeds in the same folder: refused.
    assert wsd.main(["train", "--arm", "A", "--arena", "6x6", "--seeds", "0,1", "--out", str(runs),
                     "--budget", "toy"]) == 0
    assert wsd.main(["train", "--arm", "A", "--arena", "6x6", "--seeds", "0,1,2", "--out", str(runs),
                     "--budget", "toy"]) == 2
    assert wsd.main(["evaluate", "--runs", str(runs), "--out", str(out), "--trials", "3"]) == 0
    doc = json.loads((out / "results.json").read_text())
    assert [(p["arm"], p["arena"], p["mode"]) for p in doc["policies"]] == [("A", "6x6", "mean"),
                                                                           ("A", "12x12", "mean")]
    assert doc["scenarios"] == list(wsd.EVAL_SCENARIOS)
    for p in doc["policies"]:
        assert p["seeds"] == [0, 1] and set(p["scenarios"]) == set(wsd.EVAL_SCENARIOS)
        assert p["scenarios"]["random"]["trials_per_seed"] == 3
        assert p["training"]["env_steps_per_member"] == 512 and len(p["training"]["eval_success"]) == 2
    assert {d["scenario"] for d in doc["differences"]} == set(wsd.EVAL_SCENARIOS)
    assert "Toy budget" in (out / "results.md").read_text()
    for name in ("curves.json", "transfer.png", "curves.png", "room_size.png"):
        assert (out / name).is_file()
    # Cached per sweep: a second evaluation flies nothing.
    cached = json.loads((folder / wsd.EVAL_FILE).read_text())
    assert cached["key"]["trials"] == 3 and list(cached["modes"]) == ["mean"]
    assert np.isfinite(doc["policies"][0]["scenarios"]["rooms-6"]["success_rate"])
