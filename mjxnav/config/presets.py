"""Presets: functions that build a fresh `TrainConfig` (`preset("gpu")`)."""

from __future__ import annotations

import dataclasses

from mjxnav.config.base import ConfigError
from mjxnav.config.sections import (
    ArenaConfig,
    CurriculumConfig,
    EnvConfig,
    PPOConfig,
    RandomizationConfig,
    RewardConfig,
    TrainConfig,
)
from mjxnav.scenarios import LEVELS_MIX

# ----------------------------------------------------------------------------------- presets


def _paper() -> TrainConfig:
    """Table 1 as printed: 4056 steps per batch, 20 full-batch updates, lr 3e-3, MC returns."""
    return TrainConfig(
        env=EnvConfig(scenario="6x6"),
        ppo=PPOConfig(
            num_envs=8,
            unroll_length=507,  # 8 * 507 = 4056 timesteps per batch
            num_minibatches=1,
            num_epochs=20,
            learning_rate=3e-3,
            max_grad_norm=0.0,
            gamma=0.99,
            gae_lambda=1.0,
            clip_epsilon=0.2,
            value_coef=1.0,
            action_std="fixed",
            action_variance=0.6,
            total_timesteps=200_000_000,
        ),
        iterations_per_chunk=1,
        checkpoint_every_chunks=500,
    )


def _gpu() -> TrainConfig:
    """Thousands of MJX environments on one accelerator, the randomized environment, 2e8 steps.

    The recipe departs from the paper where docs/recipe.md says and why: R_dis on the shortest
    path through the gap (`RewardConfig.distance_mode="path"`), a critic that also reads the
    layout (`PPOConfig.privileged_critic`), the goal offset scaled by 5 m instead of 15 m,
    R_clear at -0.3 with a 0.3 s look-ahead, the min-pool LiDAR encoder (the nearest range of
    each 9-beam sector), 256-256 hidden layers, 4,096 environments at lr 3e-3 decayed linearly,
    the velocity command limited to 2 m/s per axis (the paper gives R_v's 3 m/s threshold and no
    bound on the action), half the training layouts `random-dense` (4-8 cylinders in place
    of 0-4), and half the resets replaying a layout the policy failed (prioritized level replay,
    `CurriculumConfig.replay_prob` 0.5). Only the reward and the critic read the layout; the
    actor reads the paper's observation, pooled. Evaluation stays on `random`.
    """
    return TrainConfig(
        env=EnvConfig(scenario="random:1,random-dense:1", backend="mjx", goal_scale_m=5.0,
                      max_speed_cmd_mps=2.0, curriculum=CurriculumConfig(replay_prob=0.5),
                      reward=RewardConfig(distance_mode="path", k_clear=-0.3,
                                          clear_lookahead_s=0.3)),
        ppo=PPOConfig(
            num_envs=4096,
            num_minibatches=8,
            learning_rate=3e-3,
            lr_schedule="linear",
            action_std="learned",
            action_variance=0.25,
            privileged_critic=True,
            lidar_encoder="minpool",
            hidden_sizes=(256, 256),
            total_timesteps=200_000_000,
        ),
        checkpoint_every_chunks=40,
        eval_every_chunks=16,
        eval_scenario="random",
        eval_trials=1000,
    )


def _cpu() -> TrainConfig:
    """The default without an accelerator: the 6x6 arena, the rigid backend, about 10 minutes.

    The 6x6 arena needs 6 walls and no cylinder, so the model holds 6 wall and 2 cylinder
    slots: the LiDAR, the main cost on a CPU, casts against 8 primitives instead of 16. The
    learning rate decays linearly to 0, which lets the policy settle by the end of the run
    (at a constant rate, 10 M steps ended anywhere between 44 % and 79 % success in our runs;
    with the decay, 96-97 %).
    """
    return TrainConfig(
        env=EnvConfig(scenario="6x6", backend="rigid", reward=RewardConfig(distance_mode="signed"),
                      arena=ArenaConfig(max_walls=6, max_cylinders=2, random_num_cylinders=2)),
        ppo=PPOConfig(
            learning_rate=1e-3,
            lr_schedule="linear",
            action_std="learned",
            action_variance=0.25,
            total_timesteps=10_000_000,
        ),
        eval_every_chunks=20,
    )


def _tiny() -> TrainConfig:
    """Seconds on a CPU: for tests and notebooks."""
    return TrainConfig(
        env=EnvConfig(scenario="6x6", backend="rigid", episode_steps=100),
        ppo=PPOConfig(
            num_envs=16,
            unroll_length=16,
            num_minibatches=1,
            num_epochs=2,
            learning_rate=1e-3,
            hidden_sizes=(32, 32),
            total_timesteps=16 * 16 * 4,
        ),
        iterations_per_chunk=2,
        checkpoint_every_chunks=1,
        eval_trials=8,
        progress=False,
    )


TRAINING_RANDOMIZATION = RandomizationConfig(
    lidar_noise=(0.0, 0.05), lidar_noise_frac=(0.0, 0.02), lidar_dropout=(0.0, 0.05),
    lidar_offset_deg=(0.0, 3.0), obs_latency=(0, 3), action_latency=(0, 3), mass=(-0.2, 0.2),
    thrust=(-0.1, 0.1), motor_tau=(-0.3, 0.3), wind=(0.0, 1.5), gust=(0.0, 0.5),
    yaw_offset_deg=(0.0, 20.0), start_speed=(0.0, 1.0), pos_noise=(0.0, 0.05),
    vel_noise=(0.0, 0.1), pos_bias=(0.0, 0.1), vel_bias=(0.0, 0.05),
)
"""The ranges the `*-dr` presets train with (issue 15): LiDAR noise up to 5 cm plus 2 %, 5 %
dropout, a 3 degree mounting offset; 0-3 steps of observation and action latency; mass +-20 %,
thrust coefficient +-10 %, motor time constant +-30 %; wind up to 1.5 m/s plus gusts of 0.5 m/s
(about 2 m/s at most); start heading up to 20 degrees off (the heading drift of aggressive
flight, README) and up to 1 m/s of start velocity; position and velocity estimates with 5 cm and
0.1 m/s of noise and 10 cm and 5 cm/s of slow bias."""


def randomized(cfg: TrainConfig, ranges: RandomizationConfig = TRAINING_RANDOMIZATION) -> TrainConfig:
    """`cfg` with `ranges` drawn per episode in training (and in its periodic evaluations)."""
    return dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, randomization=ranges))


LEVELS_MEMORY = {"scan_memory_frames": 2, "scan_memory_period_steps": 2}
"""The `gpu-levels` preset's scan memory: two earlier pooled scans, 2 and 4 steps (0.04 s,
0.08 s) old. A cylinder at 1.5 m/s moves 6 and 12 cm between them, about a sector's width at
1 m (5.8 degrees); the differences with the present scan are the only motion the actor sees."""


def _gpu_levels() -> TrainConfig:
    """The `gpu` preset on issue 39's `levels` mix (`mjxnav.scenarios.LEVELS_MIX`: random,
    clutter, narrow and dynamic equally often), with 12 cylinder slots (dynamic's 4-12, clutter's
    8-12) and the scan memory `LEVELS_MEMORY` so that the actor can see motion from the LiDAR
    alone. Evaluation stays on `random`.

    Two departures from the `gpu` preset, each from a three-seed sweep on one H200
    (experiments/results/levels/: fresh3939/plr_vs_noplr_<level>/, random2612/plr_vs_noplr/):
    - no layout curriculum (replay_prob 0): with it the policy flew fewer of 1000 fresh layouts
      per level (pooled over seeds: clutter -9, narrow -12, dynamic -3, random -3 points; over
      seeds the random interval includes 0). Replays of failed layouts may return mostly to
      `dynamic`, which the planners fly at 27-36 %;
    - each environment draws its next layout once per rollout ("rollout"), not on every step:
      5.1 against 3.0 M env steps/s in steady state over three members (181 against 264 s of
      training for 2e8 steps each), with the same success on every level within the seeds'
      spread."""
    cfg = _gpu()
    env = dataclasses.replace(cfg.env, scenario=LEVELS_MIX, arena=ArenaConfig(max_cylinders=12),
                              curriculum=dataclasses.replace(cfg.env.curriculum, replay_prob=0.0),
                              layout_draw="rollout",
                              **LEVELS_MEMORY)
    return dataclasses.replace(cfg, env=env)


def _gpu_long() -> TrainConfig:
    """The `gpu` preset at 5e8 steps, 2.5 times the paper's 2e8 budget (issue 38's "more
    samples" lever; the learning rate still decays linearly to 0, now over 5e8 steps)."""
    cfg = _gpu()
    return dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, total_timesteps=500_000_000))


def _gpu_dr() -> TrainConfig:
    """The `gpu` preset trained under `TRAINING_RANDOMIZATION`: its nominal counterpart for a
    nominal vs randomized comparison."""
    return randomized(_gpu())


def _cpu_dr() -> TrainConfig:
    """The `cpu` preset trained under `TRAINING_RANDOMIZATION`."""
    return randomized(_cpu())


PRESETS = {"paper": _paper, "gpu": _gpu, "cpu": _cpu, "tiny": _tiny, "gpu-dr": _gpu_dr,
           "cpu-dr": _cpu_dr, "gpu-levels": _gpu_levels, "gpu-long": _gpu_long}
"""Preset name -> function building a fresh TrainConfig."""


def preset(name: str) -> TrainConfig:
    """A fresh TrainConfig for a preset name (paper, gpu, cpu, tiny, gpu-dr, cpu-dr,
    gpu-levels, gpu-long)."""
    if name not in PRESETS:
        raise ConfigError(f"preset must be one of {', '.join(PRESETS)} (got {name!r})")
    return PRESETS[name]()
