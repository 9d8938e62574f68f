"""The committed policies load and fly: `policies/gpu/` (the `gpu` preset with its layout
curriculum, 2e8 steps of the rigid backend on an H100, 96 % on 1000 held-out random layouts), `policies/gpu-cp/` (the same preset
trained and flown with the LiDAR velocity limiter at 0.28 m, H200, 97 %), `policies/cpu/`
(the `cpu` default, 6x6) and `policies/levels/` (the `gpu-levels` preset, H200: 91 % of
random layouts, 70 % of `narrow`).

Each flies a small batch of fresh held-out layouts on the rigid backend and must succeed far
more often than chance allows for a broken file: with the measured success rates (about 96 % in
random layouts, 97-100 % in 6x6) the thresholds below fail by bad luck with a probability of
about 1e-4 (binomial tails: 32 trials at 92 % give fewer than 22 successes with probability
2e-5; 24 trials at 95 % fewer than 18 with 1.3e-4; 32 at 88 % fewer than 20 with 4e-5), while a policy with mixed-up weights or
observation layout flies 0-10 %.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from mjxnav.config import preset
from mjxnav.evaluation.report import summarize
from mjxnav.evaluation.trials import run_trials, scenario_layouts
from mjxnav.learn.checkpoint import load_policy
from mjxnav.task.env import NavEnv

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.parametrize("name, scenario, trials, at_least", [
    ("gpu", "random", 32, 22),
    ("gpu-cp", "random", 32, 22),
    ("cpu", "6x6", 24, 18),
    ("levels", "random", 32, 20),
])
def test_committed_policy_flies_fresh_layouts(name, scenario, trials, at_least, fresh_seed):
    folder = ROOT / "policies" / name
    assert (folder / "policy.json").stat().st_size + (folder / "policy.npz").stat().st_size < 1 << 20
    policy = load_policy(folder)
    cfg = dataclasses.replace(policy.env_config, backend="rigid")
    layouts = scenario_layouts(scenario, trials, fresh_seed, cfg.arena)
    summary = summarize(run_trials(policy, NavEnv(cfg), layouts, seed=fresh_seed).outcome)
    successes = round(summary["success_rate"] * trials)
    assert successes >= at_least, summary
    assert np.isfinite(summary["min_clearance_m"])


def test_gpu_policy_is_the_preset():
    """policies/gpu was trained by the `gpu` preset as it stands: the same environment and the
    same PPO settings, as `load_policy` reads them back from policy.json. The simulation backend
    may differ: the shipped seed was trained on the rigid backend (`--env.backend rigid`), which
    gives the MJX preset's success to within the seeds' spread (the README's Measured table)."""
    policy = load_policy(ROOT / "policies" / "gpu")
    cfg = preset("gpu")
    assert policy.env_config.backend in ("mjx", "rigid")
    assert policy.env_config == dataclasses.replace(cfg.env, backend=policy.env_config.backend)
    assert policy.ppo_config == cfg.ppo


def test_levels_policy_is_the_preset():
    """policies/levels was trained by the `gpu-levels` preset as it stands (no layout
    curriculum, the "rollout" draw), on the rigid backend."""
    policy = load_policy(ROOT / "policies" / "levels")
    cfg = preset("gpu-levels")
    assert policy.env_config == dataclasses.replace(cfg.env, backend=policy.env_config.backend)
    assert policy.ppo_config == cfg.ppo


def test_gpu_cp_policy_is_the_preset_with_the_limiter():
    """policies/gpu-cp is the `gpu` preset with `--env.collision-prevention.dist-m 0.28` and
    nothing else changed, so that evaluating or exporting it flies it through the limiter."""
    policy = load_policy(ROOT / "policies" / "gpu-cp")
    cfg = preset("gpu")
    limiter = dataclasses.replace(cfg.env.collision_prevention, dist_m=0.28)
    assert policy.env_config.collision_prevention.enabled
    # Trained before the preset took the layout curriculum (issue 38): the preset without it.
    assert policy.env_config == dataclasses.replace(
        cfg.env, backend=policy.env_config.backend, collision_prevention=limiter,
        curriculum=dataclasses.replace(cfg.env.curriculum, replay_prob=0.0))
    assert policy.ppo_config == cfg.ppo
