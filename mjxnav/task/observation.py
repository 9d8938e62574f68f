"""The observation layout: one ordered list of named fields that the env builds and every
consumer decodes from (as brax's and MuJoCo Playground's observations are described).

`layout(env_config)` gives the `ObservationLayout` of a config (cached per config). Today's
observation, 423 values each in [-1, 1], is

| field | size | encoding of the physical value |
| --- | --- | --- |
| `goal` | 2 | (goal - position) / goal_scale_m, x y of the frame |
| `velocity` | 2 | (vx, vy) / velocity_scale_mps, of the frame |
| `lidar` | num_beams (417) | ranges r as 2 r / range_m - 1 (-1 contact, +1 nothing in range) |
| `scan_memory` | frames x sectors (off by default) | past scans, pooled, encoded as `lidar` (below) |
| `prev_action` | 2 | the previous action (the clipped policy output, zero after a reset) |

and the whole vector is clipped to [-1, 1] (NaN read as 0) after encoding.

`scan_memory` is there only with `EnvConfig.scan_memory_frames` > 0 (not in the paper, whose
observation holds the present scan only): that many earlier scans, `scan_memory_period_steps`
control steps apart, each reduced to the nearest range of every sector of
`scan_memory_beams` beams (`ScanMemory`). The LiDAR does not see its rear 90 degrees, and
an obstacle passed at the side leaves the scan while it is still close; the memory keeps it in
the observation for frames x period steps. Whoever builds observations (the env, the C MuJoCo
flights, a vehicle's onboard code) keeps the history `ScanMemory` describes.

Moving obstacles (the `dynamic` level): the memory is also how the policy perceives motion
from the LiDAR alone (no obstacle velocity is observed): a sector whose nearest range differs
between the remembered scans and the present one holds something moving relative to the
vehicle. The `gpu-levels` preset uses 2 frames 2 steps apart (`presets.LEVELS_MEMORY`:
`--env.scan-memory-frames 2 --env.scan-memory-period-steps 2`); ONNX export carries the
field like any other (`tests/test_export.py` flies a scan-memory policy through ONNX).

The frame (`EnvConfig.obs_frame`) is the one of the policy's horizontal vectors, in and out:
"world" (the paper's as printed) has the goal offset, the velocity and the action (a velocity
command) in the world frame; "heading" has all three in the vehicle's heading frame (x along
the heading, y to its left), the frame the LiDAR fan is laid out in, so that a policy's whole
input and output turn with the vehicle: the scan never disagrees with the goal offset and the
velocity, and a heading error looks to the policy like the arena turned the other way about
the vehicle (the flight is that one's, turned back: the policy is equivariant).
`encode` turns the `planar` fields (goal, velocity) by minus the heading it is given;
`command_to_world` turns an action by plus the heading; in "world" both leave them untouched.
The heading is the vehicle's *estimated* yaw (what a real drone rotates by); in this model the
attitude estimate is exact, so it is the body's yaw, `quat_yaw(quat)`, without the LiDAR's
mounting offset (`RandomizationConfig.lidar_offset_deg`), a sensor error the vehicle does not
know (if it did, it would calibrate it out of the scan).

    obs_layout = observation.layout(env_config)
    obs = obs_layout.encode({"goal": goal - xy, "velocity": vxy, "lidar": ranges,
                             "prev_action": a}, heading_rad=yaw)  # the env's observation (jnp or np)
    command = obs_layout.command_to_world(a, yaw) * max_speed_cmd_mps  # m/s, world
    ranges = obs_layout.decode(obs, "lidar")        # m, from any (..., size) observation
    parts = obs_layout.split(obs)                   # name -> obs[..., slice(name)]
    obs_layout.describe()                           # JSON: slices, sizes, meanings, scales

`encode` and `decode` work on NumPy and JAX arrays alike (the C MuJoCo flights of
`mjxnav.sim2sim` build the same observation in NumPy), on any leading batch shape.

The *sensed* fields (goal, velocity, LiDAR) come first: observation latency
(`mjxnav.task.randomize`) delays that prefix, `sensed_size` long, while the previous action is
current. Adding a sensor is one `Field` here (its name, size, encoding and meaning, built from
its config entry in `layout`) and the env passing its raw value to `encode`; every consumer
that decodes by name keeps working, and the policy and ONNX metadata describe it.

This module imports nothing of mjxnav (the config is read by attribute), so `mjxnav.config`
can size the observation from it.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Mapping

import jax.numpy as jnp
import numpy as np

FRAMES = ("world", "heading")
"""The frames the policy's horizontal vectors may be given in (`EnvConfig.obs_frame`)."""


def rotate_planar(vectors, angle_rad, xp=None):
    """Horizontal vectors (..., 2) turned counter-clockwise by angle_rad (...,) rad (NumPy or JAX)."""
    xp = xp or _namespace(vectors, angle_rad)
    c, s = xp.cos(angle_rad), xp.sin(angle_rad)
    x, y = vectors[..., 0], vectors[..., 1]
    return xp.stack([c * x - s * y, s * x + c * y], axis=-1)


@dataclasses.dataclass(frozen=True)
class Field:
    """One named part of the observation: `size` values, encoded from a physical value.

    The base field passes its value through unchanged (the previous action)."""

    name: str
    size: int
    meaning: str
    """What the encoded values are, for people reading a policy's metadata."""
    sensed: bool = True
    """Whether the value is sensed, and so lags under observation latency."""
    planar: bool = False
    """Whether the value is a horizontal vector (2,), given in the layout's frame."""

    def encode(self, value):
        """The field's observation values from the physical value (..., size)."""
        return value

    def decode(self, part):
        """The physical value from the field's observation values (..., size)."""
        return part

    def constants(self) -> dict:
        """The field's encoding constants, by name (JSON-ready)."""
        return {}

    def describe(self) -> dict:
        """JSON-ready: meaning, size, whether sensed, and the encoding constants."""
        return {"meaning": self.meaning, "size": self.size, "sensed": self.sensed,
                "planar": self.planar, **self.constants()}


@dataclasses.dataclass(frozen=True)
class Scaled(Field):
    """value / scale (the goal offset in m, the velocity in m/s)."""

    scale: float = 1.0
    scale_name: str = "scale"
    """What `describe` calls the scale (the config field it comes from)."""

    def constants(self) -> dict:
        return {self.scale_name: self.scale}

    def encode(self, value):
        return value / self.scale

    def decode(self, part):
        return part * self.scale


@dataclasses.dataclass(frozen=True)
class Ranges(Field):
    """LiDAR ranges r (m) as 2 r / range_m - 1: -1 is contact, +1 nothing within range_m."""

    range_m: float = 5.0
    fov_deg: float = 270.0

    def constants(self) -> dict:
        return {"num_beams": self.size, "fov_deg": self.fov_deg, "range_m": self.range_m}

    def encode(self, value):
        return 2.0 * value / self.range_m - 1.0

    def decode(self, part):
        return (part + 1.0) * (self.range_m / 2)


def sector_minima(ranges, beams: int, xp=None):
    """(..., num_beams) -> (..., ceil(num_beams / beams)): the minimum of each run of `beams`
    adjacent ranges, the last run holding the remainder (padded with its own last range).
    NumPy or JAX (the min-pool LiDAR encoder and the scan memory share it)."""
    xp = xp or _namespace(ranges)
    n = ranges.shape[-1]
    sectors = -(-n // beams)
    pad = sectors * beams - n
    x = xp.pad(ranges, [(0, 0)] * (ranges.ndim - 1) + [(0, pad)], mode="edge")
    return xp.min(x.reshape(*ranges.shape[:-1], sectors, beams), axis=-1)


@dataclasses.dataclass(frozen=True)
class ScanMemory(Ranges):
    """Past LiDAR scans, pooled: `frames` scans, `period_steps` control steps apart (the newest
    `period_steps` steps old), each as the nearest range of every sector of `beams` adjacent
    beams (`sector_minima`), newest first, encoded as the ranges are (2 r / range_m - 1).

    The history behind it is a (frames * period_steps, sectors) array of pooled scans, newest
    first, that the observer keeps from one control step to the next:

        history = memory.start(ranges)            # an episode's first scan: every lag reads it
        values = memory.read(history)             # (frames * sectors,) m, for encode()
        history = memory.push(history, ranges)    # then remember this step's scan

    `read` comes before `push`, so the newest remembered scan is `period_steps` steps old; at
    an episode's start (and until the history fills) the lags read its first scan. The env
    (JAX) and the C MuJoCo flights (NumPy) run these same methods."""

    frames: int = 1
    period_steps: int = 5
    beams: int = 9
    num_beams: int = 417

    @property
    def sectors(self) -> int:
        return -(-self.num_beams // self.beams)

    @property
    def length(self) -> int:
        """Rows of the history: the oldest lag, in control steps."""
        return self.frames * self.period_steps

    def constants(self) -> dict:
        return {"frames": self.frames, "period_steps": self.period_steps,
                "sector_beams": self.beams, "sectors": self.sectors,
                "num_beams": self.num_beams, "fov_deg": self.fov_deg, "range_m": self.range_m}

    def start(self, ranges, xp=None):
        """The history (..., length, sectors) of an episode whose first scan is `ranges`."""
        xp = xp or _namespace(ranges)
        pooled = sector_minima(ranges, self.beams, xp)
        return xp.broadcast_to(pooled[..., None, :], (*pooled.shape[:-1], self.length, self.sectors))

    def read(self, history):
        """The remembered scans (..., frames * sectors) m: rows period_steps - 1, 2 period_steps
        - 1, ... of the history, newest first."""
        picked = history[..., self.period_steps - 1::self.period_steps, :]
        return picked.reshape(*history.shape[:-2], self.frames * self.sectors)

    def push(self, history, ranges, xp=None):
        """The history with this step's scan `ranges` (..., num_beams) m as its newest row."""
        xp = xp or _namespace(history, ranges)
        pooled = sector_minima(ranges, self.beams, xp)
        return xp.concatenate([pooled[..., None, :], history[..., :-1, :]], axis=-2)

    def empty(self, xp):
        """A history (length, sectors) of zeros, before an episode's first scan."""
        return xp.zeros((self.length, self.sectors), xp.float32)


class NoMemory:
    """The observation without a scan memory (the paper's): the same methods as `ScanMemory`,
    over an empty (0, 0) history, remembering nothing."""

    def empty(self, xp):
        return xp.zeros((0, 0), xp.float32)

    def start(self, ranges, xp=None):
        return self.empty(xp or _namespace(ranges))

    def read(self, history):
        return None

    def push(self, history, ranges, xp=None):
        return history


@dataclasses.dataclass(frozen=True)
class ObservationLayout:
    """Ordered, named fields of the observation vector (see the module docstring)."""

    fields: tuple[Field, ...]
    frame: str = "world"
    """The frame of the planar fields and of the action: one of `FRAMES`."""

    def __post_init__(self):
        if self.frame not in FRAMES:
            raise ValueError(f"the observation frame must be one of {', '.join(FRAMES)} "
                             f"(got {self.frame!r})")
        names = [f.name for f in self.fields]
        if len(set(names)) != len(names):
            raise ValueError(f"observation fields must have distinct names (got {names})")
        sensed = [f.sensed for f in self.fields]
        if sensed != sorted(sensed, reverse=True):
            raise ValueError("the sensed observation fields must come first (observation "
                             f"latency delays that prefix): got {names}")

    # ------------------------------------------------------------------ where things lie

    @property
    def size(self) -> int:
        """Length of the observation vector."""
        return sum(f.size for f in self.fields)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.fields)

    @property
    def sensed_size(self) -> int:
        """Length of the sensed prefix (the part observation latency delays)."""
        return sum(f.size for f in self.fields if f.sensed)

    def field(self, name: str) -> Field:
        for f in self.fields:
            if f.name == name:
                return f
        raise KeyError(f"the observation has no field {name!r} (fields: {', '.join(self.names)})")

    def slice(self, name: str) -> slice:
        """Where field `name` lies: obs[..., layout.slice(name)]."""
        start = 0
        for f in self.fields:
            if f.name == name:
                return slice(start, start + f.size)
            start += f.size
        raise KeyError(f"the observation has no field {name!r} (fields: {', '.join(self.names)})")

    # ------------------------------------------------------------------ building, reading

    def split(self, obs) -> dict[str, Any]:
        """name -> obs[..., slice(name)], the encoded values of each field."""
        return {name: obs[..., self.slice(name)] for name in self.names}

    def build(self, parts: Mapping[str, Any], xp=None):
        """Concatenate already-encoded parts (name -> (..., size)) in layout order; no clipping."""
        xp = xp or _namespace(*parts.values())
        if set(parts) != set(self.names):
            raise KeyError(f"observation parts must be exactly {', '.join(self.names)} "
                           f"(got {', '.join(parts)})")
        for f in self.fields:
            if parts[f.name].shape[-1] != f.size:
                raise ValueError(f"observation field {f.name!r} has {f.size} values "
                                 f"(got shape {tuple(parts[f.name].shape)})")
        return xp.concatenate([parts[name] for name in self.names], axis=-1)

    def encode(self, values: Mapping[str, Any], xp=None, heading_rad=None):
        """The observation from each field's physical value (planar ones in the world frame):
        in the "heading" frame the planar fields turned by -heading_rad (...,) rad (required
        then, ignored in "world"), every field encoded, concatenated in layout order, NaN read
        as 0 and clipped to [-1, 1] (what the env emits)."""
        xp = xp or _namespace(*values.values())
        if self.frame == "heading":
            if heading_rad is None:
                raise ValueError("a heading-frame observation needs the heading (heading_rad)")
            values = {name: rotate_planar(v, -heading_rad, xp) if self.field(name).planar else v
                      for name, v in values.items()}
        obs = self.build({f.name: f.encode(values[f.name]) for f in self.fields}, xp)
        return xp.clip(xp.nan_to_num(obs), -1.0, 1.0)

    def command_to_world(self, action, heading_rad, xp=None):
        """The world-frame direction (..., 2) of an action (..., 2) given in the layout's frame:
        in "heading" turned by +heading_rad (...,) rad, in "world" the action itself."""
        if self.frame == "world":
            return action
        return rotate_planar(action, heading_rad, xp)

    def action_meaning(self, action: str = "action", scale: str = "max_speed_cmd_mps") -> str:
        """What the action is, for people reading a policy's metadata; `action` and `scale`
        name the action and the action scale in the formula."""
        if self.frame == "world":
            return f"world-frame velocity command (vx, vy) = {action} * {scale}"
        return (f"heading-frame velocity command (forward, left) = {action} * {scale}, turned "
                "into the world frame by the vehicle's yaw at the start of each control period")

    def decode(self, obs, name: str):
        """Field `name`'s physical value from observations (..., size)."""
        return self.field(name).decode(obs[..., self.slice(name)])

    def describe(self) -> dict:
        """JSON-ready description: size, field order, and per field its [start, stop) slice,
        size, meaning and constants (for policy.json and the ONNX metadata)."""
        out: dict = {"size": self.size, "order": list(self.names), "sensed_size": self.sensed_size,
                     "frame": self.frame}
        for f in self.fields:
            s = self.slice(f.name)
            out[f.name] = {"slice": [s.start, s.stop], **f.describe()}
        return out


def _namespace(*arrays):
    """numpy for NumPy inputs (and Python numbers), jax.numpy as soon as one input is a JAX array
    or tracer."""
    if all(isinstance(a, (np.ndarray, np.generic, float, int)) for a in arrays):
        return np

    return jnp


@functools.lru_cache(maxsize=64)
def layout(env_config) -> ObservationLayout:
    """The observation layout of an `EnvConfig` (cached: configs are frozen)."""
    cfg = env_config
    frame = cfg.obs_frame
    heading = "heading frame (x along the vehicle's yaw, y to its left)"
    goal_axes, velocity_axes = ("world x y", "world") if frame == "world" else (heading, heading)
    fields = [
        Scaled("goal", 2, f"(goal - position) / goal_scale_m, {goal_axes}, clipped to [-1, 1]",
               planar=True, scale=cfg.goal_scale_m, scale_name="goal_scale_m"),
        Scaled("velocity", 2, f"(vx, vy) / velocity_scale_mps, {velocity_axes}, clipped to [-1, 1]",
               planar=True, scale=cfg.velocity_scale_mps, scale_name="velocity_scale_mps"),
        Ranges("lidar", cfg.lidar.num_beams, "ranges r as 2 r / range_m - 1; beam i at "
               "yaw - fov/2 + i fov / (num_beams - 1), counter-clockwise",
               range_m=cfg.lidar.range_m, fov_deg=cfg.lidar.fov_deg),
    ]
    frames, beams = cfg.scan_memory_frames, cfg.scan_memory_beams
    if frames:
        period, sectors = cfg.scan_memory_period_steps, -(-cfg.lidar.num_beams // beams)
        fields.append(ScanMemory(
            "scan_memory", frames * sectors,
            f"{frames} past scans, {period} control steps apart (the newest {period} steps old), "
            f"each as the nearest range of every {beams}-beam sector ({sectors} sectors), encoded "
            "as lidar; newest first", range_m=cfg.lidar.range_m, fov_deg=cfg.lidar.fov_deg,
            frames=frames, period_steps=period, beams=beams, num_beams=cfg.lidar.num_beams))
    fields.append(Field("prev_action", 2, "the previous action (the clipped policy output"
                        + ("" if frame == "world" else
                           ", in the heading frame, as the policy emitted it")
                        + "), zero after a reset", sensed=False))
    return ObservationLayout(tuple(fields), frame=frame)
