"""Configs to and from JSON-ready dicts, with the keys renamed since a file was written."""

from __future__ import annotations

import dataclasses
from typing import Any

from mjxnav.config.base import ConfigError, _hints
from mjxnav.config.sections import EnvConfig, TrainConfig


def override(cfg, values) -> Any:
    """`cfg` with each dotted field of `values` replaced, e.g. {"ppo.num_envs": 256,
    "env.arena.max_walls": 6}; nested configs are rebuilt (and so checked) on the way up.
    An unknown path raises a ConfigError naming it."""
    out = cfg
    for path, value in dict(values).items():
        out = _replace_path(out, path.split("."), value, path)
    return out


def _replace_path(obj, parts: list[str], value, path: str):
    head, rest = parts[0], parts[1:]
    if not dataclasses.is_dataclass(obj) or head not in {f.name for f in dataclasses.fields(obj)}:
        raise ConfigError(f"{path} is not a config field")
    new = _replace_path(getattr(obj, head), rest, value, path) if rest else value
    return dataclasses.replace(obj, **{head: new})


def to_dict(cfg) -> dict:
    """A JSON-ready dict of any config dataclass."""
    return dataclasses.asdict(cfg)


RENAMED_KEYS = (
    (EnvConfig, "arena", str, "scenario"),
    (EnvConfig, "arena_config", dict, "arena"),
    (TrainConfig, "eval_arena", str, "eval_scenario"),
)
"""Keys of files written before a field was renamed, which `from_dict` still reads: (config
class, old key, type of the old value, field now). Applied in order, each only where the key
holds a value of that type: so an EnvConfig's "arena" holding a string is the old scenario name
(`EnvConfig.scenario`), while "arena" holding a dict is the new `ArenaConfig`, and the old
"arena_config" then moves into its place (issue 14). A file holding both an old key and its
new name is rejected."""


def _renamed_keys(cls, data: dict) -> dict:
    """`data` with the old keys of `RENAMED_KEYS` for `cls` under their current names."""
    renames = [(old, kind, new) for c, old, kind, new in RENAMED_KEYS if c is cls]
    if not renames:
        return data
    data = dict(data)
    for old, kind, new in renames:
        if old in data and isinstance(data[old], kind):
            if new in data:
                raise ConfigError(f"{cls.__name__} holds both {old!r} (the name before {new!r}) "
                                  f"and {new!r}")
            data[new] = data.pop(old)
    return data


def from_dict(cls, data: dict):
    """Rebuild a config dataclass from `to_dict` output: nested configs by their type hints,
    tuples restored; keys renamed since the file was written read as their new fields
    (`RENAMED_KEYS`); unknown keys rejected."""
    kwargs = {}
    hints = _hints(cls)
    for key, value in _renamed_keys(cls, data).items():
        if key not in hints:
            raise ConfigError(f"{cls.__name__} has no field {key!r}")
        kind = hints[key]
        if dataclasses.is_dataclass(kind) and isinstance(value, dict):
            kwargs[key] = from_dict(kind, value)
        elif isinstance(value, list):
            kwargs[key] = tuple(value)
        else:
            kwargs[key] = value
    return cls(**kwargs)
