"""Typed, frozen configuration for every part of mjxnav, with presets and validation.

One source of truth for defaults: each field's default lives in `sections`, once. Presets
(`presets`) are functions that build a fresh config (`preset("gpu")`); the CLI
(`python -m mjxnav.train`) overrides any field with `--section.field value`. Each section checks
its own fields when it is built (`validation`), raising a `ConfigError` (a `ValueError`) whose
one-line message names the field and the allowed range, so a config that exists is valid and
consumers do not check it again. `io` turns configs into JSON-ready dicts and back, reading the
keys of older files; `shapes` gives the sizes that follow from a config.

Where a value comes from the paper (Tables 1-2) or from PX4 / the Iris model, the field's
docstring says so (`docs/sources.md` lists the sources).
"""

from mjxnav.config.base import MAX_INT, ConfigError
from mjxnav.config.distill import DistillConfig
from mjxnav.config.io import RENAMED_KEYS, from_dict, load_config_json, override, to_dict
from mjxnav.config.presets import (LEVELS_MEMORY, PRESETS, TRAINING_RANDOMIZATION, preset,
                                   randomized)
from mjxnav.config.sections import (
    ArenaConfig,
    Backend,
    CollisionPreventionConfig,
    ControlConfig,
    CurriculumConfig,
    EnvConfig,
    LidarConfig,
    ObsFrame,
    PPOConfig,
    RandomizationConfig,
    RewardConfig,
    TrainConfig,
)
from mjxnav.config.shapes import conv_output_length, pool_sectors
from mjxnav.config.validation import (
    RANDOMIZATION_LIMITS,
    check_control_rates,
    check_lidar_encoder,
    check_randomization_range,
    parse_arena_mix,
    validate,
    validate_arena,
    validate_collision_prevention,
    validate_control,
    validate_curriculum,
    validate_distill,
    validate_env,
    validate_lidar,
    validate_ppo,
    validate_randomization,
    validate_reward,
)

__all__ = [
    "load_config_json",
    "ConfigError",
    "MAX_INT",
    "Backend",
    "ObsFrame",
    "ArenaConfig",
    "LidarConfig",
    "ControlConfig",
    "RewardConfig",
    "RandomizationConfig",
    "CollisionPreventionConfig",
    "CurriculumConfig",
    "EnvConfig",
    "PPOConfig",
    "TrainConfig",
    "DistillConfig",
    "validate_distill",
    "RANDOMIZATION_LIMITS",
    "check_lidar_encoder",
    "parse_arena_mix",
    "validate_arena",
    "validate_collision_prevention",
    "validate_lidar",
    "check_randomization_range",
    "validate_randomization",
    "validate_control",
    "validate_curriculum",
    "check_control_rates",
    "validate_env",
    "validate_reward",
    "validate_ppo",
    "validate",
    "conv_output_length",
    "pool_sectors",
    "TRAINING_RANDOMIZATION",
    "LEVELS_MEMORY",
    "randomized",
    "PRESETS",
    "preset",
    "override",
    "to_dict",
    "RENAMED_KEYS",
    "from_dict",
]
