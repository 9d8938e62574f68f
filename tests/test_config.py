"""mjxnav.config: configs that check themselves, JSON round trips, and files written before a
field was renamed (`config.RENAMED_KEYS`: `EnvConfig.arena` -> `scenario`,
`EnvConfig.arena_config` -> `arena`, `TrainConfig.eval_arena` -> `eval_scenario`)."""

import dataclasses
import json
from pathlib import Path

import pytest

from mjxnav.learn import checkpoint as ckpt
from mjxnav import errors
from mjxnav.cli import train as train_cli
from mjxnav.runs import rundir
from mjxnav.config import (PRESETS, ArenaConfig, ConfigError, ControlConfig, EnvConfig, LidarConfig,
                           PPOConfig, RandomizationConfig, RewardConfig, TrainConfig, from_dict, override,
                           preset, to_dict)

ROOT = Path(__file__).resolve().parents[1]


def old_keys(train_dict: dict) -> dict:
    """A TrainConfig dict as written before the rename."""
    doc = json.loads(json.dumps(train_dict))
    env = doc["env"]
    env["arena_config"] = env.pop("arena")
    env["arena"] = env.pop("scenario")
    doc["eval_arena"] = doc.pop("eval_scenario")
    return doc


@pytest.mark.parametrize("name", ["cpu", "gpu", "tiny", "paper"])
def test_old_format_train_config_loads(name):
    cfg = preset(name)
    old = old_keys(to_dict(cfg))
    assert "scenario" not in old["env"] and isinstance(old["env"]["arena"], str)
    assert from_dict(TrainConfig, old) == cfg
    assert from_dict(EnvConfig, old["env"]) == cfg.env
    assert from_dict(TrainConfig, json.loads(json.dumps(to_dict(cfg)))) == cfg


def test_new_keys_are_the_fields():
    d = to_dict(preset("cpu"))
    assert d["env"]["scenario"] == "6x6" and d["env"]["arena"]["max_walls"] == 6
    assert d["eval_scenario"] == "6x6"
    assert not {"arena_config"} & set(d["env"]) and "eval_arena" not in d


def test_old_and_new_key_together_rejected():
    d = to_dict(EnvConfig())
    with pytest.raises(ConfigError, match="'arena'.*'scenario'"):
        from_dict(EnvConfig, {**d, "arena": "6x6"})
    with pytest.raises(ConfigError, match="'arena_config'.*'arena'"):
        from_dict(EnvConfig, {**d, "arena_config": to_dict(ArenaConfig())})
    with pytest.raises(ConfigError, match="'eval_arena'.*'eval_scenario'"):
        from_dict(TrainConfig, {"eval_arena": "6x6", "eval_scenario": "9x9"})
    with pytest.raises(ConfigError, match="no field 'arena_confi'"):
        from_dict(EnvConfig, {"arena_confi": {}})


def test_committed_policy_written_before_rename_loads():
    doc = json.loads((ROOT / "policies" / "cpu" / ckpt.POLICY_JSON).read_text())
    assert isinstance(doc["env_config"]["arena"], str) and "arena_config" in doc["env_config"]
    policy = ckpt.load_policy(ROOT / "policies" / "cpu")
    assert policy.env_config.scenario == doc["env_config"]["arena"]
    assert policy.env_config.arena == from_dict(ArenaConfig, doc["env_config"]["arena_config"])


@pytest.mark.parametrize("path", sorted(str(p.relative_to(ROOT)) for p in
                                        (ROOT / "experiments" / "results").rglob("config.json")))
def test_committed_run_configs_load(path):
    doc = json.loads((ROOT / path).read_text())
    cfg = from_dict(TrainConfig, doc["config"])
    env = doc["config"]["env"]
    if "scenario" in env:  # written after the renames
        assert cfg.env.scenario == env["scenario"] and cfg.eval_scenario == doc["config"]["eval_scenario"]
        assert cfg.env.arena == from_dict(ArenaConfig, env["arena"])
    else:  # before: "arena" was the scenario name, "eval_arena" the evaluation's
        assert cfg.env.scenario == env["arena"] and cfg.eval_scenario == doc["config"]["eval_arena"]


def test_resume_compares_after_renaming():
    current = to_dict(preset("tiny"))
    assert rundir._same_run(old_keys(current), current)
    other = old_keys(current)
    other["env"]["arena"] = "9x9"
    assert not rundir._same_run(other, current)


def test_arena_flag_is_a_deprecated_alias(capsys):
    cfg, name, _ = train_cli.parse_args(["--preset", "tiny", "--arena", "9x9"])
    assert name == "tiny" and cfg.env.scenario == "9x9"
    err = capsys.readouterr().err
    assert "--arena is deprecated" in err and len(err.strip().splitlines()) == 1
    cfg, _, _ = train_cli.parse_args(["--preset", "tiny", "--scenario", "9x9"])
    assert cfg.env.scenario == "9x9" and "deprecated" not in capsys.readouterr().err
    cfg, _, _ = train_cli.parse_args(["--preset", "tiny", "--env.scenario", "12x12",
                                  "--eval-scenario", "9x9", "--env.arena.max-walls", "7"])
    assert (cfg.env.scenario, cfg.eval_scenario, cfg.env.arena.max_walls) == ("12x12", "9x9", 7)
    with pytest.raises(errors.UsageError, match="disagree"):
        train_cli.parse_args(["--preset", "tiny", "--arena", "9x9", "--scenario", "6x6"])


# ------------------------------------------------------------------------- configs check themselves

@pytest.mark.parametrize("build, message", [
    (lambda: ArenaConfig(max_walls=3), "env.arena.max_walls must be >= 6"),
    (lambda: LidarConfig(fov_deg=float("nan")), "env.lidar.fov_deg must be a finite number"),
    (lambda: ControlConfig(max_tilt_deg=95.0), "env.control.max_tilt_deg must be in (0, 90)"),
    (lambda: RewardConfig(distance_mode="euclid"), "env.reward.distance_mode must be one of approach, signed, path"),
    (lambda: RandomizationConfig(mass=(0.2, 0.1)), "env.randomization.mass must be a pair"),
    (lambda: EnvConfig(backend="bullet"), "env.backend must be one of mjx, rigid"),
    (lambda: EnvConfig(control=ControlConfig(velocity_rate_hz=300.0)), "env.control.velocity_rate_hz must be a divisor"),
    (lambda: PPOConfig(lr_schedule="cosine"), "ppo.lr_schedule must be one of constant, linear"),
    (lambda: PPOConfig(num_envs=6, unroll_length=5, num_minibatches=4), "ppo.num_minibatches must be a divisor"),
    (lambda: TrainConfig(eval_scenario="moon"), "eval_scenario must be one of random"),
    (lambda: PPOConfig(lidar_encoder="cnn"), "ppo.lidar_encoder must be one of mlp, conv, minpool, convpool"),
    (lambda: PPOConfig(pool_beams=0), "ppo.pool_beams must be a whole number >= 1 (got 0)"),
    (lambda: TrainConfig(ppo=PPOConfig(lidar_encoder="minpool", pool_beams=500)),
     "ppo.pool_beams must be in .1, 417. (the LiDAR's beams) (got 500)"),
    (lambda: PPOConfig(conv_kernels=(8,)), "ppo.conv_kernels must be one width per layer of conv_channels (2)"),
    (lambda: PPOConfig(conv_strides=(4, 2, 1)), "ppo.conv_strides must be one stride per layer"),
    (lambda: PPOConfig(conv_strides=(4, 0)), "ppo.conv_strides must be one or more whole numbers >= 1"),
    (lambda: PPOConfig(conv_channels=(), conv_kernels=(), conv_strides=()),
     "ppo.conv_channels must be one or more whole numbers >= 1"),
    (lambda: TrainConfig(ppo=PPOConfig(lidar_encoder="conv", conv_channels=(4, 4, 4, 4),
                                       conv_kernels=(8, 8, 8, 8), conv_strides=(4, 4, 4, 4))),
     "ppo.conv_kernels must be a stack (with conv_strides=(4, 4, 4, 4)) that leaves >= 1 output "
     "position on the 417 LiDAR beams (got (8, 8, 8, 8))"),  # 417 -> 103 -> 24 -> 5 -> none
])
def test_a_bad_value_cannot_be_built(build, message):
    """Every config validates itself on construction (and on dataclasses.replace), naming the
    field by its path in TrainConfig, as the command line spells it."""
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        build()


def test_replace_checks_too():
    cfg = preset("tiny")
    with pytest.raises(ConfigError, match="ppo.num_envs must be >= 1"):
        dataclasses.replace(cfg.ppo, num_envs=0)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_round_trip_through_json(name):
    cfg = preset(name)
    assert from_dict(TrainConfig, json.loads(json.dumps(to_dict(cfg)))) == cfg


def test_conv_stack_depth_is_checked_only_for_the_conv_encoder():
    """A stack too deep for the scan is no error while the MLP reads the ranges; with the conv
    encoder it is, against the env's own beam count."""
    deep = dict(conv_channels=(4, 4, 4), conv_kernels=(8, 8, 8), conv_strides=(4, 4, 4))
    TrainConfig(ppo=PPOConfig(**deep))  # 417 -> 103 -> 24 -> 5
    TrainConfig(ppo=PPOConfig(lidar_encoder="conv", **deep))
    with pytest.raises(ConfigError, match="on the 90 LiDAR beams"):  # 90 -> 21 -> 4 -> none
        TrainConfig(env=EnvConfig(lidar=LidarConfig(num_beams=90)),
                    ppo=PPOConfig(lidar_encoder="conv", **deep))


def test_conv_encoder_round_trips_and_old_files_load_as_mlp(tmp_path):
    cfg = dataclasses.replace(preset("tiny"), ppo=dataclasses.replace(
        preset("tiny").ppo, lidar_encoder="conv", conv_channels=(8, 8, 4), conv_kernels=(5, 3, 3),
        conv_strides=(2, 2, 1)))
    path = tmp_path / "config.json"
    path.write_text(json.dumps({"config": to_dict(cfg)}))
    again = from_dict(TrainConfig, json.loads(path.read_text())["config"])
    assert again == cfg and again.ppo.conv_kernels == (5, 3, 3)
    # A config written before the encoder fields existed loads as the MLP it was trained with.
    old = to_dict(preset("gpu"))
    for name in ("lidar_encoder", "conv_channels", "conv_kernels", "conv_strides", "pool_beams"):
        del old["ppo"][name]
    mlp = dataclasses.replace(preset("gpu"), ppo=dataclasses.replace(preset("gpu").ppo,
                                                                      lidar_encoder="mlp"))
    assert from_dict(TrainConfig, old) == mlp and preset("gpu").ppo.lidar_encoder == "minpool"


def test_conv_encoder_on_the_command_lines():
    from mjxnav.cli import sweep

    args = ["--preset", "tiny", "--ppo.lidar-encoder", "conv", "--ppo.conv-channels", "8", "16",
            "--ppo.conv-kernels", "6", "3", "--ppo.conv-strides", "3", "1"]
    cfg, _, _ = train_cli.parse_args(args)
    assert (cfg.ppo.lidar_encoder, cfg.ppo.conv_channels, cfg.ppo.conv_kernels,
            cfg.ppo.conv_strides) == ("conv", (8, 16), (6, 3), (3, 1))
    swept, members, _ = sweep.parse_args([*args, "--seeds", "0,1"])
    assert swept.ppo == cfg.ppo and len(members) == 2
    assert train_cli.parse_args(["--preset", "tiny"])[0].ppo.lidar_encoder == "mlp"


def test_override_replaces_dotted_fields_and_checks_them():
    cfg = override(preset("cpu"), {"ppo.num_envs": 64, "env.arena.max_walls": 7, "seed": 5})
    assert cfg.ppo.num_envs == 64 and cfg.env.arena.max_walls == 7 and cfg.seed == 5
    assert cfg.env.lidar == preset("cpu").env.lidar
    with pytest.raises(ConfigError, match="ppo.no_such is not a config field"):
        override(cfg, {"ppo.no_such": 1})
    with pytest.raises(ConfigError, match="env.arena.max_walls must be >= 6"):
        override(cfg, {"env.arena.max_walls": 3})
