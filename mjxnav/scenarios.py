"""The scenario registry: the names a config, the evaluator and the command lines accept.

A scenario is a layout generator `fn(config: ArenaConfig, key: jax.Array | None) -> Layout`
registered under a name with `register_scenario`. `EnvConfig.scenario` and `TrainConfig.eval_scenario`
store names (or a weighted mix of them), validation asks this registry, and
`mjxnav.sim.arena.scenario(name, key)` looks the generator up here, so a new arena generator is one
function and one `register_scenario` call:

    from mjxnav.scenarios import register_scenario

    def corridor(cfg, key):
        ...  # build and return a mjxnav.sim.layout.Layout with cfg.max_walls / max_cylinders slots

    register_scenario("corridor", corridor, description="a 2 m corridor with one turn")

The built-in generators live in `mjxnav.sim.arena`; they are registered below by entry point
("module:function", as Gymnasium registers environments), so that this module imports nothing of
mjxnav: `mjxnav.config` validates names against it without importing the generators, and
`mjxnav.sim.arena` stands above both. A generator is imported on its first `get(name).generate` call.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
from collections.abc import Callable, Mapping
from typing import Any


@dataclasses.dataclass(frozen=True)
class Scenario:
    """One registered scenario."""

    name: str
    entry_point: Callable[..., Any] | str
    """`fn(config, key, **kwargs) -> Layout`, or "module:function" naming it."""
    kwargs: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    """Extra keyword arguments bound to the generator (the side of a square arena...)."""
    description: str = ""
    fixed: bool = False
    """The layout ignores the key (Table 3): one deterministic trial stands for all."""
    places_cylinders: bool = False
    """The scenario puts cylinders in the arena (so a model needs cylinder slots for it)."""
    in_default: bool = True
    """Flown by an evaluation that names no scenarios (`default_names`); a study's own test
    scenarios are registered with False, so a default evaluation stays the paper's set."""
    moves: bool = False
    """Its cylinders move (`Layout.cyl_velocity`): an environment on it runs the obstacle
    motion (`mjxnav.sim.motion.stage`); static scenarios do not pay for it."""

    @property
    def generate(self) -> Callable[..., Any]:
        """`fn(config, key) -> Layout`."""
        return _resolve(self.entry_point, tuple(sorted(self.kwargs.items())))


@functools.lru_cache(maxsize=None)
def _resolve(entry_point, kwargs: tuple) -> Callable[..., Any]:
    fn = entry_point
    if isinstance(entry_point, str):
        module, _, attr = entry_point.partition(":")
        fn = getattr(importlib.import_module(module), attr)
    return functools.partial(fn, **dict(kwargs)) if kwargs else fn


_REGISTRY: dict[str, Scenario] = {}


def register_scenario(name: str, fn: Callable[..., Any] | str, *, kwargs: Mapping[str, Any] | None = None,
                      description: str = "", fixed: bool = False, places_cylinders: bool = False,
                      in_default: bool = True, moves: bool = False,
                      replace: bool = False) -> Scenario:
    """Register `fn(config, key, **kwargs) -> Layout` under `name`; returns its `Scenario`.

    Names may not contain ',' or ':' (the separators of a weighted mix such as "6x6:1,random:3").
    Registering a taken name raises ValueError unless `replace=True`.
    """
    if not isinstance(name, str) or not name or any(c in name for c in ",: "):
        raise ValueError(f"a scenario name must be a non-empty string without ',', ':' or spaces "
                         f"(got {name!r})")
    if name in _REGISTRY and not replace:
        raise ValueError(f"scenario {name!r} is already registered (pass replace=True to replace it)")
    if not (callable(fn) or (isinstance(fn, str) and ":" in fn)):
        raise ValueError(f"scenario {name!r}: fn must be callable or 'module:function' (got {fn!r})")
    spec = Scenario(name, fn, dict(kwargs or {}), description, fixed, places_cylinders,
                    in_default, moves)
    _REGISTRY[name] = spec
    return spec


def unregister_scenario(name: str) -> None:
    """Remove a registered scenario (tests and notebooks that register their own use it)."""
    _REGISTRY.pop(name, None)


def names() -> tuple[str, ...]:
    """Registered names, in registration order (the built-ins first)."""
    return tuple(_REGISTRY)


def default_names() -> tuple[str, ...]:
    """The registered names an evaluation flies when it names none (`Scenario.in_default`)."""
    return tuple(n for n, spec in _REGISTRY.items() if spec.in_default)


def get(name: str) -> Scenario:
    """The registered scenario `name`; KeyError listing the registered names otherwise."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KeyError(f"scenario must be one of {', '.join(_REGISTRY)} (got {name!r})") from None


def is_registered(name: str) -> bool:
    return name in _REGISTRY


# ------------------------------------------------------------------------------------ built-in

_ARENA = "mjxnav.sim.arena:"
# Registration order is the order of evaluate's default list and of its tables.
register_scenario("random", _ARENA + "random_layout", places_cylinders=True,
                  description="Figure 10: enclosure, wall, gap, start, goal and cylinders drawn per key")
for _side in (6, 9, 12):
    register_scenario(f"{_side}x{_side}", _ARENA + "square_layout", kwargs={"side_m": float(_side)},
                      description=f"Figure 7: a {_side} m square with the interior wall and its gap")
register_scenario("open", _ARENA + "square_layout", kwargs={"side_m": None},
                  description="Figure 7's interior wall with no enclosure")
for _env, _cyl in (("env1", True), ("env2", False), ("env3", False), ("env4", False)):
    register_scenario(_env, _ARENA + "table3_layout", kwargs={"name": _env}, fixed=True,
                      places_cylinders=_cyl, description=f"Table 3's {_env} as printed")
register_scenario("random-dense", _ARENA + "random_layout", kwargs={"dense": True},
                  places_cylinders=True,
                  description="random's layouts with random_num_cylinders..max_cylinders cylinders "
                              "(4-8 by default, against 0-4): a training mix's harder share")
# The wall-size study's test rooms and unseen obstacles (experiments/wall_size_decisive.py).
ROOM_SIDE_RANGES_M = {"rooms-6": (6.0, 7.5), "rooms-9": (8.25, 9.75), "rooms-12": (10.5, 12.0),
                      "rooms-6-12": (6.0, 12.0)}
"""Room-side ranges (m) of the `rooms-*` test scenarios (`mjxnav.sim.arena.rooms_layout`): a
quarter of `random`'s 6-12 m at each training arena's side (6 m at the bottom, 12 m at the
top, 9 m in the middle), and the whole range."""
for _name, (_lo, _hi) in ROOM_SIDE_RANGES_M.items():
    register_scenario(_name, _ARENA + "rooms_layout", kwargs={"side_range_m": (_lo, _hi)},
                      in_default=False,
                      description=f"random's room, wall and gap with each side {_lo:g}-{_hi:g} m, "
                                  "a 1.5 m gap and no cylinders")
for _env in ("env1u", "env2u", "env3u", "env4u"):
    register_scenario(_env, _ARENA + "table3_unseen_layout", kwargs={"name": _env}, fixed=True,
                      places_cylinders=True, in_default=False,
                      description=f"Table 3's room and {_env[:-1]}'s gap with unseen obstacles: a "
                                  "free-standing turned box, a cylinder of another radius")
register_scenario("table3-unseen", _ARENA + "table3_unseen_layout", places_cylinders=True,
                  in_default=False,
                  description="one of env1u..env4u per key, start and goal jittered by +-0.15 m")
# Issue 39's harder static levels (mjxnav.sim.levels).
register_scenario("clutter", "mjxnav.sim.levels:clutter_layout", places_cylinders=True,
                  in_default=False,
                  description="random's room with 8-16 cylinders of radius 0.2-0.5 m (capped by "
                              "max_cylinders) and free-standing turned boxes")
register_scenario("narrow", "mjxnav.sim.levels:narrow_layout", in_default=False,
                  description="an S-bend: two interior walls with 0.7-1.0 m gaps on opposite sides")
register_scenario("dynamic", "mjxnav.sim.levels:dynamic_layout", places_cylinders=True,
                  in_default=False, moves=True,
                  description="random's room with 4-12 cylinders (capped by max_cylinders) moving "
                              "at 0.3-1.5 m/s, bouncing off the walls and each other")
LEVELS_MIX = "random:1,clutter:1,narrow:1,dynamic:1"
"""The `levels` training mix of issue 39: every level, equally often."""
register_scenario("levels", "mjxnav.sim.levels:levels_layout", places_cylinders=True,
                  in_default=False, moves=True, description=f"the mix {LEVELS_MIX}")
del _side, _env, _cyl, _name, _lo, _hi
