"""Shared pieces of the config sections: the error type and the field checks."""

from __future__ import annotations

import dataclasses
import functools
import math
import typing
from typing import Literal


class ConfigError(ValueError):
    """An out-of-range or unknown configuration value; the message names the field."""


# -------------------------------------------------------------------------------- validation


def _check(ok: bool, name: str, allowed: str, value) -> None:
    if not ok:
        raise ConfigError(f"{name} must be {allowed} (got {value!r})")


MAX_INT = 2**31 - 1
"""Largest integer a config field may hold: JAX runs in int32."""


def _finite_fields(obj, prefix: str) -> None:
    """Every float field (or tuple of floats) finite, every int field within int32, recursing into
    nested configs that do not check themselves: NaN or inf is never a meaningful setting."""
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            if not _checks_itself(v):
                _finite_fields(v, f"{prefix}{f.name}.")
            continue
        for x in (v if isinstance(v, tuple) else (v,)):
            if isinstance(x, bool):
                continue
            if isinstance(x, float):
                _check(math.isfinite(x), f"{prefix}{f.name}", "a finite number", v)
            elif isinstance(x, int):
                _check(-MAX_INT <= x <= MAX_INT, f"{prefix}{f.name}", f"at most {MAX_INT} in size", v)


def _checks_itself(section) -> bool:
    """Whether a config section validates its own fields when built (its `__post_init__`)."""
    return hasattr(type(section), "__post_init__")


def _positive(obj, prefix: str, *names: str) -> None:
    for n in names:
        v = getattr(obj, n)
        _check(v > 0 and math.isfinite(v), f"{prefix}{n}", "> 0", v)


def _range_pair(value, name: str, low: float = 0.0) -> None:
    ok = len(value) == 2 and low < value[0] <= value[1] and all(map(math.isfinite, value))
    _check(ok, name, f"a pair low <= high with low > {low}", value)


@functools.lru_cache(maxsize=None)
def _hints(cls) -> dict:
    """Field name -> resolved type of a config dataclass."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def _literal_fields(obj, prefix: str) -> None:
    """Every field typed `Literal[...]` holds one of its values (the type is the only list),
    recursing into nested configs that do not check themselves."""
    for name, kind in _hints(type(obj)).items():
        if dataclasses.is_dataclass(kind):
            if not _checks_itself(getattr(obj, name)):
                _literal_fields(getattr(obj, name), f"{prefix}{name}.")
        elif typing.get_origin(kind) is Literal:
            allowed = typing.get_args(kind)
            value = getattr(obj, name)
            _check(value in allowed, f"{prefix}{name}", "one of " + ", ".join(map(str, allowed)), value)
