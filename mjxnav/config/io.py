"""Configs to and from JSON-ready dicts, with the keys renamed since a file was written."""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Any, Literal

from mjxnav import io_safe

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


def _type_name(kind) -> str:
    return getattr(kind, "__name__", None) or str(kind).replace("typing.", "")


def _checked(value, kind, path: str):
    """`value` (from JSON) as a value of the type hint `kind`, or a one-line ConfigError naming
    the field, the type and what it got: exact types (a bool is no int, a string no number),
    finite numbers, tuples of the right length (JSON lists become tuples)."""

    def bad(want: str):
        shown = repr(value)
        raise ConfigError(f"{path} must be {want} (got {shown[:60]}{'...' if len(shown) > 60 else ''})")

    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if kind is typing.Any:
        return value
    if origin is Literal:
        if not any(type(value) is type(a) and value == a for a in args):
            bad("one of " + ", ".join(map(repr, args)))
        return value
    if origin in (typing.Union, types.UnionType):
        for option in args:
            try:
                return _checked(value, option, path)
            except ConfigError:
                continue
        bad(" or ".join(_type_name(a) for a in args))
    if kind is type(None):
        if value is not None:
            bad("null")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            bad(f"a list ({_type_name(kind)})")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_checked(v, args[0], f"{path}[{i}]") for i, v in enumerate(value))
        if args and len(value) != len(args):
            bad(f"a list of {len(args)} values")
        return tuple(_checked(v, a, f"{path}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if kind is bool:
        if not isinstance(value, bool):
            bad("true or false")
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            bad("a whole number")
        return value
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            bad("a number")
        if not math.isfinite(value):
            bad("a finite number")
        return float(value) if isinstance(value, int) else value
    if kind is str:
        if not isinstance(value, str):
            bad("a string")
        return value
    if dataclasses.is_dataclass(kind):
        if not isinstance(value, dict):
            bad(f"an object ({kind.__name__})")
        return from_dict(kind, value, path)
    return value


def from_dict(cls, data: dict, path: str = ""):
    """Rebuild a config dataclass from `to_dict` output (or a user's JSON): every value checked
    against the field's type hint (`_checked`: exact types, finite numbers, nested configs by
    their hints, lists as tuples); keys renamed since the file was written read as their new
    fields (`RENAMED_KEYS`); unknown keys rejected. Errors are one-line ConfigErrors naming
    the field by its dotted path (prefixed with `path`)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{path or cls.__name__} must be an object (got {type(data).__name__})")
    kwargs = {}
    hints = _hints(cls)
    prefix = f"{path}." if path else ""
    for key, value in _renamed_keys(cls, data).items():
        if key not in hints:
            raise ConfigError(f"{cls.__name__} has no field {key!r}")
        kwargs[key] = _checked(value, hints[key], prefix + key)
    return cls(**kwargs)


def load_config_json(path, what: str = "", max_depth: int = io_safe.MAX_JSON_DEPTH) -> dict:
    """A JSON object of a file a user may have edited (config.json, policy.json), through
    `mjxnav.io_safe.load_json` (a nesting limit, no NaN or Infinity); otherwise a one-line
    ConfigError "WHAT PATH is damaged and cannot be read (why)". Its configs are then read with
    `from_dict`."""
    try:
        return io_safe.load_json(path, max_depth)
    except io_safe.BadJSON as e:
        lead = f"{what} " if what else ""
        raise ConfigError(f"{lead}{path} is damaged and cannot be read ({e.reason})") from None
