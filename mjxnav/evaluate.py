"""Batched, reproducible evaluation of a policy on named scenarios.

Each trial is the first episode of one environment: `trials` layouts are drawn from the
scenario with keys derived from `seed` and the scenario's name (so they are held out from
training, whose layouts come from the training seed), every environment starts with
`NavEnv.reset_to(layout)`, and all of them fly `episode_steps` steps in one `lax.scan`
(`mjxnav.rollout.rollout`), by which time every first episode has ended. Actions are the policy
mean (deterministic, the default) or samples.

Per scenario it reports success, collision and timeout rates with 95 % Wilson intervals, time
to the first goal reach (over the trials that reached it), path length, mean and maximum
speed, minimum clearance between the footprint and any obstacle, and LiDAR utilization (the
share of beams returning under the maximum range, averaged over the flights), and the heading
drift: per trial the largest turn of the heading away from its start (`heading_drift_deg`;
the controller holds the start heading, and in aggressive flight it drifts), as its mean, 90th
percentile and maximum over the trials.

Every failed trial also gets exactly one failure class (`FAILURE_CLASSES`, computed from the
recorded positions and the layout by `failure_classes`), reported as `failure/<class>_rate`
(a share of all trials, so the classes sum to 1 - success rate) with Wilson intervals. Across
the classes, `collision_unseen_rate` counts the collisions whose contact point lay outside the
LiDAR's 270-degree fan at contact (the rear blind sector): the obstacle hit was not in the scan,
which separates a policy that ignores what it sees from one that backs or slides into what it
can no longer see (its observation has no memory).

Anything with the `Actor` interface flies the same harness: a trained `Policy` (wrapped in
`PolicyActor`) or one of the reference planners of `mjxnav.planners`.

`python -m mjxnav.evaluate --policy RUN_DIR` (or `--planner privileged|lidar`) writes
DIR/results.json, DIR/results.md, the figures of `mjxnav.plots` and, per scenario with
failures, `<scenario>_failures.png` (a few example flights of each failure class). The default
DIR is RUN_DIR/eval, or, when that already holds an evaluation (the training run's own, say),
the first free RUN_DIR/eval-2, eval-3, ...: nothing is replaced unless `--out` names it.

`--perturb NAME=VALUE` (repeatable) flies under fixed perturbations of
`EnvConfig.randomization` (`mjxnav.randomize`): `--perturb lidar_noise=0.05 --perturb
obs_latency=2 --perturb mass=0.15 --perturb gust=1.0`; `NAME=LOW:HIGH` draws each trial's value
from the range instead. They replace the ranges a policy was trained with (`--preset gpu-dr`),
under which it flies otherwise; `--perturb off` flies it nominally. `python -m
experiments.robustness` sweeps the magnitudes.

`--obs-frame world|heading` flies a policy with the other frame of `EnvConfig.obs_frame` than
its own (goal offset, velocity and action in the world or the vehicle's heading frame): a
world-frame policy flown in the heading frame sees and does the same at yaw 0, and becomes
indifferent to a heading offset (`--perturb yaw_offset_deg=20`).

`--collision-prevention DIST_M[:DELAY_S]` flies it (or a planner) through the LiDAR velocity
limiter of `mjxnav.safety` (`EnvConfig.collision_prevention`, after PX4's Collision
Prevention): the command's speed toward what the scan sees is limited so that the vehicle
stops DIST_M from it, allowing DELAY_S (default 0.4 s) for the controller's lag; `off` flies a
policy trained with the limiter without it.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import sys
import zlib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from typing import Any, Protocol

from mjxnav import arena, lidar
from mjxnav.rotations import wrap_angle
from mjxnav import rollout as rollout_lib
from mjxnav import scenarios as registry
from mjxnav.checkpoint import (CheckpointError, Policy, atomic_write, atomic_write_json, device_info,
                               load_policy, probe_writable, versions)
from mjxnav.config import (RANDOMIZATION_LIMITS, ArenaConfig, CollisionPreventionConfig, EnvConfig,
                           LidarConfig, RandomizationConfig, check_randomization_range, to_dict)
from mjxnav.observation import FRAMES



@struct.dataclass
class Rollout:
    """Trials of one scenario. N trials, T = episode_steps, B = LiDAR beams."""

    layouts: arena.Layout  # every leaf (N, ...)
    position: jax.Array  # (T, N, 3) m, vehicle position at the end of each step
    velocity: jax.Array  # (T, N, 3) m/s
    alive: jax.Array  # (T, N) bool, the step belongs to the trial's (first) episode
    ranges: jax.Array  # (T, B) m, LiDAR of trial 0 at the start of each step
    outcome: dict  # name -> (N,) per trial: the env's episode/* figures of its (first) episode,
    # plus max_speed_mps and ended (1.0 if the episode ended within episode_steps)
    yaw: Any = None  # (T, N) rad, the vehicle's heading at the end of each step; None (a
    # hand-built Rollout) reads as the layout's start heading throughout


def layout_keys(scenario: str, trials: int, seed: int) -> jax.Array:
    """Keys of the evaluation layouts: a stream of `seed` and the scenario's name."""
    base = jax.random.fold_in(jax.random.PRNGKey(seed), zlib.crc32(scenario.encode()) & 0x7FFFFFFF)
    return jax.random.split(base, trials)


def scenario_layouts(scenario: str, trials: int, seed: int, arena_config, jitter_m: float = 0.0):
    """`trials` layouts of a scenario, start positions optionally jittered by +-jitter_m."""
    keys = layout_keys(scenario, trials, seed)
    layouts = jax.vmap(lambda k: arena.scenario(scenario, k, arena_config))(keys)
    if jitter_m > 0:
        noise = jax.random.uniform(jax.random.PRNGKey(seed + 1), (trials, 2), minval=-jitter_m,
                                   maxval=jitter_m)
        layouts = layouts.replace(start=layouts.start + noise)
    return layouts


class Actor(Protocol):
    """What flies an evaluation: a batched, jittable map from observations to actions.

    `init(params, layouts, obs)` gives the actor's carry (any pytree, e.g. a planner's per-env
    mode or distance field) for N environments at their reset: layouts (N, ...) and obs
    (N, observation_size). `act(params, carry, obs, info, key)` maps the batched observation
    (N, observation_size), the env's batched `state.info` and one PRNG key to actions (N, 2) in
    [-1, 1] (the env scales them by `max_speed_cmd_mps`) and the next carry. Implementations
    must be hashable (frozen dataclasses): the compiled rollout is cached per (env, actor).
    """

    def init(self, params: Any, layouts: arena.Layout, obs: jax.Array) -> Any: ...

    def act(self, params: Any, carry: Any, obs: jax.Array, info: dict,
            key: jax.Array) -> tuple[jax.Array, Any]: ...


@dataclasses.dataclass(frozen=True)
class PolicyActor:
    """A trained policy as an `Actor`: `networks.act` on the batch, no carry; params are the
    policy's parameters (a jit argument, so one compiled rollout serves every checkpoint)."""

    networks: Any
    deterministic: bool = True

    def init(self, params, layouts, obs):
        return ()

    def act(self, params, carry, obs, info, key):
        return self.networks.act(params, obs, key, self.deterministic), carry


@functools.lru_cache(maxsize=8)
def _rollout_fn(env, actor):
    steps = env.config.episode_steps

    def run(params, layouts, key, perturbations):
        n = layouts.start.shape[0]
        k_reset, k_act = jax.random.split(key)
        reset_keys = jax.random.split(k_reset, n)
        state = (jax.vmap(env.reset_to)(layouts, reset_keys) if perturbations is None
                 else jax.vmap(env.reset_to)(layouts, reset_keys, perturbations))
        names = [k for k in state.metrics if k.startswith("episode/")]

        def policy(state, step_key, carry):
            action, carry = actor.act(params, carry, state.obs, state.info, step_key)
            return action, carry, None

        def record(step: rollout_lib.Step):
            info = step.next_state.info
            return (info["final_position"], info["final_velocity"], info["final_yaw"], step.alive,
                    env.obs_layout.decode(step.state.obs[0], "lidar"))

        def outcome(acc, step: rollout_lib.Step):
            """The first episode's episode/* figures and its top speed."""
            result, max_speed = acc
            metrics = step.next_state.metrics
            result = {k: jnp.where(step.first_end, metrics[k], result[k]) for k in names}
            speed = jnp.linalg.norm(step.next_state.info["final_velocity"][:, :2], axis=-1)
            max_speed = jnp.where(step.alive, jnp.maximum(max_speed, speed), max_speed)
            return result, max_speed

        zeros = jnp.zeros((n,), jnp.float32)
        unroll = rollout_lib.rollout(jax.vmap(env.step), policy, state, k_act, steps,
                                     carry=actor.init(params, layouts, state.obs), record=record,
                                     fold=(({k: zeros for k in names}, zeros), outcome))
        pos, vel, yaw, alive, ranges = unroll.records
        result, max_speed = unroll.fold
        outcome = {k.removeprefix("episode/"): v for k, v in result.items()}
        outcome["max_speed_mps"] = max_speed
        outcome["max_heading_drift_deg"] = heading_drift_deg(yaw, alive, state.info["final_yaw"])
        outcome["ended"] = unroll.ended.astype(jnp.float32)
        return Rollout(layouts=layouts, position=pos, velocity=vel, alive=alive, ranges=ranges,
                       outcome=outcome, yaw=yaw)

    return jax.jit(run)


def heading_drift_deg(yaw: jax.Array, alive: jax.Array, start_yaw: jax.Array) -> jax.Array:
    """(N,) the largest turn of the heading away from the episode's first, degrees, over each
    trial's steps: yaw (T, N) and alive (T, N) as in `Rollout`, start_yaw (N,) rad (the heading
    at reset, any start offset included). The controller holds the start heading; this is how
    far it drifted (the README's known limit)."""
    turn = jnp.abs(wrap_angle(yaw - start_yaw))
    return jnp.degrees(jnp.max(jnp.where(alive, turn, 0.0), axis=0))


def as_actor(policy, deterministic: bool = True) -> tuple[Any, Any]:
    """(actor, params) of a `Policy` (wrapped in `PolicyActor`) or of an `Actor` (params None)."""
    if isinstance(policy, Policy):
        return PolicyActor(policy.networks, bool(deterministic)), policy.params
    return policy, None


def run_trials(policy, env, layouts, seed: int = 0, deterministic: bool = True,
               params: Any = None, perturbations=None) -> Rollout:
    """Fly one episode per layout (leading axis N) with a `Policy` or an `Actor`; see the
    module docstring. `params` are passed to an Actor's `init`/`act` (a jit argument, e.g. a
    foreign trainer's weights, so that one compiled rollout serves every set).
    `perturbations` (a `randomize.Perturbation`, leaves (N, ...)) fixes each trial's
    perturbation (the env's randomization must be on; without them it draws its own).
    Rollout.outcome also gets `failure_class` and `collision_unseen` (see `classify`)."""
    actor, own = as_actor(policy, deterministic)
    params = own if params is None else params
    rollout = _rollout_fn(env, actor)(params, layouts, jax.random.PRNGKey(seed), perturbations)
    classes, unseen = classify(rollout, env.config)
    return rollout.replace(outcome={**rollout.outcome, "failure_class": classes,
                                    "collision_unseen": unseen.astype(jnp.float32)})


# ------------------------------------------------------------------------ failure classes

FAILURE_CLASSES = (
    "collision_gap_end", "collision_wall", "collision_enclosure", "collision_cylinder",
    "collision_bounds", "timeout_gap_unseen", "timeout_before_gap", "timeout_after_gap",
    "timeout_no_gap", "reached_then_left",
)
"""Why a trial failed; `failure_classes` gives each failed trial exactly one of them.

- collision_gap_end: the nearest obstacle at the collision is the interior wall and the
  contact point (the nearest point of the wall's surface) is within `GAP_END_M` of one of the
  gap's two ends (the points (wall_x, gap_lo) and (wall_x, gap_hi) on the wall's center line);
- collision_wall: the interior wall elsewhere (or any wall slot beyond the generated ones);
- collision_enclosure: one of the four enclosure walls;
- collision_cylinder: the nearest obstacle is a cylinder;
- collision_bounds: left the flight region (the open arena) or the altitude limits, or the
  state went non-finite; checked first, since then no obstacle need be near;
- timeout_gap_unseen: a timeout without a reach in which the gap was never seen (`gap_seen`);
- timeout_before_gap: a timeout, the gap seen but the goal side never reached;
- timeout_after_gap: a timeout after reaching the goal side of the interior wall: the
  vehicle's center more than half the wall's thickness beyond the wall's center line, on the
  goal's side (in the open arena, going around the wall counts too);
- timeout_no_gap: a timeout in a layout without an interior wall (Table 3's env1), where the
  three gap classes do not apply;
- reached_then_left: the goal radius was reached but the vehicle was outside it at the end
  (a timeout, whatever the gap).
"""

UNSEEN_NOTE = ("A collision is *unseen* when the obstacle's contact point lay outside the "
               "LiDAR's field of view at contact (in the rear blind sector), whatever its class.")

SUCCESS_CLASS = -1
"""The class index `failure_classes` gives a trial that succeeded."""

GAP_END_M = 0.5
"""A collision with the interior wall whose contact point lies this close to a gap end (m) is
`collision_gap_end`: within about two vehicle radii, where a flight cuts the corner."""


def gap_seen(layout: arena.Layout, xy: jax.Array, yaw: jax.Array, lidar_config) -> jax.Array:
    """Whether the LiDAR at xy (2,) m with heading yaw (rad) sees the gap: the gap's center
    (wall_x, (gap_lo + gap_hi) / 2) lies within `range_m`, inside the field of view
    (|bearing - yaw| <= fov / 2, the rear blind sector excluded) and in the clear: an exact ray
    cast toward it (`lidar.ray_box` / `ray_circle`) meets no wall or cylinder before it. A beam
    of the real fan passes within half a beam spacing (0.65 deg) of that ray. False for
    layouts without a gap."""
    wall_x, lo, hi = layout.gap[0], layout.gap[1], layout.gap[2]
    center = jnp.stack([wall_x, (lo + hi) / 2])
    rel = center - xy
    dist = jnp.linalg.norm(rel)
    direction = rel / jnp.maximum(dist, 1e-9)
    bearing = jnp.arctan2(direction[1], direction[0]) - yaw
    bearing = wrap_angle(bearing)
    in_fov = jnp.abs(bearing) <= jnp.deg2rad(lidar_config.fov_deg) / 2
    t_wall = lidar.ray_box(xy[0], xy[1], direction[0], direction[1], layout.wall_center[:, 0],
                           layout.wall_center[:, 1], layout.wall_half[:, 0], layout.wall_half[:, 1],
                           layout.wall_yaw)
    t_cyl = lidar.ray_circle(xy[0], xy[1], direction[0], direction[1], layout.cyl_center[:, 0],
                             layout.cyl_center[:, 1], layout.cyl_radius)
    t_hit = jnp.minimum(jnp.min(jnp.where(layout.wall_valid, t_wall, jnp.inf)),
                        jnp.min(jnp.where(layout.cyl_valid, t_cyl, jnp.inf)))
    clear = t_hit >= dist - 1e-3
    return layout.has_gap & (dist <= lidar_config.range_m) & in_fov & clear


def _nearest_box_point(p, center, half, yaw):
    """Nearest point (2,) of an oriented 2-D box to p (2,) (p itself when inside)."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    d = p - center
    local = jnp.stack([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
    q = jnp.clip(local, -half, half)
    return center + jnp.stack([c * q[0] - s * q[1], s * q[0] + c * q[1]])


def _classify_one(layout, position, yaw, alive, success, collision, reached,
                  env_config: EnvConfig, gap_end_m: float):
    """(class index, unseen) of one trial: position (T, 3), yaw (T,), alive (T,), the rest
    scalars; unseen says the trial collided with the contact point outside the LiDAR's field of
    view (the bearing from the heading beyond fov / 2)."""
    cfg = env_config
    idx = {name: i for i, name in enumerate(FAILURE_CLASSES)}
    last = jnp.maximum(jnp.sum(alive) - 1, 0)
    end = position[last]
    xy = end[:2]
    bounds = (~arena.in_bounds(layout, xy) | (end[2] < cfg.min_altitude_m)
              | (end[2] > cfg.max_altitude_m))

    d_wall, d_cyl = arena.obstacle_distances(layout, xy)
    slot = jnp.argmin(d_wall)
    cylinder = jnp.min(d_cyl) < d_wall[slot]
    interior = jnp.isin(slot, jnp.array(arena.INTERIOR_WALL_SLOTS))
    enclosure = jnp.isin(slot, jnp.array(arena.ENCLOSURE_WALL_SLOTS))
    contact = _nearest_box_point(xy, layout.wall_center[slot], layout.wall_half[slot],
                                 layout.wall_yaw[slot])
    # The direction of the contact from the vehicle: toward the nearest cylinder's center, or the
    # nearest wall point (its center when the vehicle overlaps the wall, where that point is xy).
    c = jnp.argmin(d_cyl)
    to_wall = jnp.where(jnp.linalg.norm(contact - xy) > 1e-6, contact - xy,
                        layout.wall_center[slot] - xy)
    toward = jnp.where(cylinder, layout.cyl_center[c] - xy, to_wall)
    bearing = jnp.arctan2(toward[1], toward[0]) - yaw[last]
    bearing = wrap_angle(bearing)
    unseen = collision & ~bounds & (jnp.abs(bearing) > jnp.deg2rad(cfg.lidar.fov_deg) / 2)
    ends = jnp.stack([jnp.stack([layout.gap[0], layout.gap[1]]),
                      jnp.stack([layout.gap[0], layout.gap[2]])])
    near_end = layout.has_gap & (jnp.min(jnp.linalg.norm(contact - ends, axis=-1)) <= gap_end_m)

    side = jnp.sign(layout.goal[0] - layout.gap[0])
    beyond = (position[:, 0] - layout.gap[0]) * side > cfg.arena.wall_thickness_m / 2
    passed = jnp.any(beyond & alive)
    # Scans are taken where the previous step ended (the start for the first one).
    scan_xy = jnp.concatenate([layout.start[None], position[:-1, :2]], axis=0)
    scan_yaw = jnp.concatenate([yaw[:1], yaw[:-1]])
    seen = jax.vmap(lambda p, h: gap_seen(layout, p, h, cfg.lidar))(scan_xy, scan_yaw)
    seen = jnp.any(seen & alive)

    collision_class = jnp.select(
        [bounds, cylinder, interior & near_end, interior, enclosure],
        [idx["collision_bounds"], idx["collision_cylinder"], idx["collision_gap_end"],
         idx["collision_wall"], idx["collision_enclosure"]], idx["collision_wall"])
    timeout_class = jnp.select(
        [reached, ~layout.has_gap, passed, seen],
        [idx["reached_then_left"], idx["timeout_no_gap"], idx["timeout_after_gap"],
         idx["timeout_before_gap"]], idx["timeout_gap_unseen"])
    cls = jnp.where(success, SUCCESS_CLASS, jnp.where(collision, collision_class, timeout_class))
    return cls.astype(jnp.int32), unseen


@functools.partial(jax.jit, static_argnames=("env_config", "gap_end_m"))
def _classify(layouts, position, yaw, alive, success, collision, reached, env_config, gap_end_m):
    return jax.vmap(_classify_one, in_axes=(0, 1, 1, 1, 0, 0, 0, None, None))(
        layouts, position, yaw, alive, success, collision, reached, env_config, gap_end_m)


def classify(rollout: Rollout, env_config: EnvConfig | None = None,
             gap_end_m: float = GAP_END_M) -> tuple[jax.Array, jax.Array]:
    """(classes, unseen), each (N,): each trial's index into `FAILURE_CLASSES` (int32,
    `SUCCESS_CLASS` = -1 if it succeeded), and whether it collided with the contact point
    outside the LiDAR's field of view (bool; `UNSEEN_NOTE`). Jitted and vmapped over trials;
    reads the rollout's layouts, positions (the collision point is the last position of the
    trial's episode), headings (`Rollout.yaw`: the scans' for `gap_seen`, the last one for the
    contact's bearing; the layout's start heading when the Rollout has none), alive mask and
    outcome (success, collision, reached)."""
    o = rollout.outcome
    position = jnp.asarray(rollout.position)
    yaw = (jnp.broadcast_to(jnp.asarray(rollout.layouts.start_yaw, jnp.float32), position.shape[:2])
           if rollout.yaw is None else jnp.asarray(rollout.yaw, jnp.float32))
    return _classify(rollout.layouts, position, yaw, jnp.asarray(rollout.alive),
                     jnp.asarray(o["success"]) > 0, jnp.asarray(o["collision"]) > 0,
                     jnp.asarray(o["reached"]) > 0, env_config or EnvConfig(), float(gap_end_m))


def failure_classes(rollout: Rollout, env_config: EnvConfig | None = None,
                    gap_end_m: float = GAP_END_M) -> jax.Array:
    """(N,) int32: each trial's index into `FAILURE_CLASSES`, `SUCCESS_CLASS` (-1) if it
    succeeded (the first half of `classify`)."""
    return classify(rollout, env_config, gap_end_m)[0]


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    center = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, center - half), min(1.0, center + half))


def difference_interval(k1: int, n1: int, k2: int, n2: int,
                        z: float = 1.959964) -> tuple[float, float, float]:
    """(p1 - p2, low, high): the difference of two independent binomial proportions k1/n1 and
    k2/n2 with its 95 % hybrid score interval, built from the two Wilson intervals (method 10 of
    R. G. Newcombe, "Interval estimation for the difference between independent proportions",
    Statistics in Medicine 17, 1998; its examples: 56/70 - 48/80 gives 0.2 [0.0524, 0.3339],
    9/10 - 3/10 0.6 [0.1705, 0.8090]). For two policies flown on the same layouts it ignores
    the pairing, so it is conservative."""
    if n1 < 1 or n2 < 1:
        raise ValueError(f"both proportions need trials (got n1={n1}, n2={n2})")
    p1, p2 = k1 / n1, k2 / n2
    l1, u1 = wilson_interval(k1, n1, z)
    l2, u2 = wilson_interval(k2, n2, z)
    d = p1 - p2
    return (d, d - math.sqrt((p1 - l1) ** 2 + (u2 - p2) ** 2),
            d + math.sqrt((u1 - p1) ** 2 + (p2 - l2) ** 2))


def summarize(outcome: dict, identical: bool = False) -> dict:
    """Scenario figures (see the module docstring) from a Rollout's per-trial outcome.

    `identical` says every trial flew the same flight (a fixed layout, mean actions, no noise):
    the rates are then those of one flight and the intervals those of a single trial.
    """
    o = {k: np.asarray(v, np.float64) for k, v in outcome.items()}
    n = len(o["success"])
    out: dict = {"trials": n, "distinct_trials": 1 if identical else n}
    for name in ("success", "collision", "timeout"):
        k = int(round(o[name].sum()))
        out[f"{name}_rate"] = k / n
        out[f"{name}_ci95"] = list(wilson_interval(int(round(o[name][0])), 1) if identical
                                   else wilson_interval(k, n))
    reached = o["reached"] > 0
    out["reached_rate"] = float(reached.mean())
    out["time_to_goal_s"] = float(o["time_to_goal_s"][reached].mean()) if reached.any() else None
    out["time_to_goal_s_std"] = float(o["time_to_goal_s"][reached].std()) if reached.any() else None
    out["path_length_m"] = float(o["path_length_m"].mean())
    out["mean_speed_mps"] = float(o["mean_speed_mps"].mean())
    out["max_speed_mps"] = float(o["max_speed_mps"].max())
    out["min_clearance_m"] = float(o["min_clearance_m"].mean())
    out["min_clearance_worst_m"] = float(o["min_clearance_m"].min())
    out["lidar_utilization"] = float(o["lidar_utilization"].mean())
    if "max_heading_drift_deg" in o:  # per trial, its largest heading drift (heading_drift_deg)
        drift = o["max_heading_drift_deg"]
        out["heading_drift_deg"] = float(drift.mean())
        out["heading_drift_p90_deg"] = float(np.percentile(drift, 90))
        out["heading_drift_max_deg"] = float(drift.max())
    out["return"] = float(o["return"].mean())
    out["episode_length_s"] = float(o["length"].mean())
    if "failure_class" in o:
        # Shares of all trials, so that they add up to the failure rate 1 - success_rate.
        classes = o["failure_class"].astype(int)
        for i, name in enumerate(FAILURE_CLASSES):
            hit = classes == i
            k = int(hit.sum())
            out[f"failure/{name}_rate"] = k / n
            out[f"failure/{name}_ci95"] = list(wilson_interval(int(hit[0]), 1) if identical
                                               else wilson_interval(k, n))
    if "collision_unseen" in o:
        # A share of all trials, as the classes are (the failure table adds its share of the
        # collisions).
        unseen = o["collision_unseen"] > 0
        k = int(unseen.sum())
        out["collision_unseen_rate"] = k / n
        out["collision_unseen_ci95"] = list(wilson_interval(int(unseen[0]), 1) if identical
                                            else wilson_interval(k, n))
    return out


def evaluate(policy, scenarios=None, trials: int = 100, seed: int = 0,
             deterministic: bool = True, jitter_m: float = 0.0, env=None, arena_config=None):
    """Summaries and rollouts of a policy on each scenario: ({name: summary}, {name: Rollout}).

    `scenarios` defaults to every registered one (`mjxnav.scenarios.names()`, asked at the call).

    `policy` is a `Policy` or an `Actor` (a planner of `mjxnav.planners`, say). Without `env`,
    it flies in its own environment config (a Policy's `env_config`, an Actor's `env_config`
    attribute, else `EnvConfig()`) except for the arena settings (`EnvConfig.arena`), which are
    `arena_config` (default: the standard `ArenaConfig()`), so policies trained with other arena
    settings (a smaller model capacity, say) meet the same layouts.
    """
    from mjxnav.env import NavEnv

    if env is None:
        own = getattr(policy, "env_config", None) or EnvConfig()
        env_config = dataclasses.replace(own, arena=arena_config or ArenaConfig())
        env = NavEnv(env_config)
    summaries, rollouts = {}, {}
    for name in registry.names() if scenarios is None else scenarios:
        layouts = scenario_layouts(name, trials, seed, env.config.arena, jitter_m)
        rollout = run_trials(policy, env, layouts, seed, deterministic)
        lidar_cfg = env.config.lidar
        identical = (registry.get(name).fixed and deterministic and jitter_m == 0
                     and lidar_cfg.noise_std_m == 0 and lidar_cfg.dropout_prob == 0
                     and not env.config.randomization.enabled)
        summary = summarize(rollout.outcome, identical)
        summary["episode_length_s"] *= env.config.control_period_s
        summaries[name], rollouts[name] = summary, rollout
    return summaries, rollouts


def markdown_table(summaries: dict) -> str:
    """A markdown table of scenario summaries."""

    def pct(s, k):
        lo, hi = s[f"{k}_ci95"]
        return f"{100 * s[f'{k}_rate']:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}]"

    def num(v, fmt="{:.2f}"):
        return "-" if v is None else fmt.format(v)

    rows = ["| scenario | trials | success [95 % CI] | collision | timeout | time to goal s | "
            "path m | mean / max speed m/s | min clearance m | LiDAR util. |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, s in summaries.items():
        trials = str(s["trials"])
        if s.get("distinct_trials", s["trials"]) != s["trials"]:
            trials += f" ({s['distinct_trials']} distinct)"
        rows.append(
            f"| {name} | {trials} | {pct(s, 'success')} | {pct(s, 'collision')} | "
            f"{pct(s, 'timeout')} | {num(s['time_to_goal_s'])} | {num(s['path_length_m'])} | "
            f"{s['mean_speed_mps']:.2f} / {s['max_speed_mps']:.2f} | {s['min_clearance_m']:.2f} | "
            f"{100 * s['lidar_utilization']:.0f} % |")
    failures = failure_table(summaries)
    return "\n".join(rows) + ("\n\n" + failures if failures else "")


def failure_table(summaries: dict) -> str:
    """A markdown table of the failure classes (shares of all trials, 95 % CI), one column per
    class that occurs in some scenario; "" when no summary has failure classes or none failed."""

    def pct(s, k):
        lo, hi = s[f"failure/{k}_ci95"]
        return f"{100 * s[f'failure/{k}_rate']:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]"

    with_classes = {n: s for n, s in summaries.items() if "failure/collision_wall_rate" in s}
    present = [c for c in FAILURE_CLASSES
               if any(s[f"failure/{c}_rate"] > 0 for s in with_classes.values())]
    if not present:
        return ""
    rows = ["| scenario | failed | " + " | ".join(c.replace("_", " ") for c in present) + " |",
            "| --- | --- | " + " | ".join("---" for _ in present) + " |"]
    for name, s in with_classes.items():
        cells = " | ".join(pct(s, c) for c in present)
        rows.append(f"| {name} | {100 * (1 - s['success_rate']):.1f} % | {cells} |")
    absent = [c for c in FAILURE_CLASSES if c not in present]
    note = (f"\n\nFailure classes as shares of all trials; none in any scenario: "
            f"{', '.join(absent)}." if absent else "\n\nFailure classes as shares of all trials.")
    unseen = [f"{name} {100 * s['collision_unseen_rate']:.1f} % "
              f"[{100 * s['collision_unseen_ci95'][0]:.1f}, {100 * s['collision_unseen_ci95'][1]:.1f}]"
              f" of all trials ({_share(s['collision_unseen_rate'], s['collision_rate'])} of its "
              f"collisions)" for name, s in with_classes.items() if "collision_unseen_rate" in s]
    if unseen:
        note += f" Unseen collisions: {'; '.join(unseen)}. {UNSEEN_NOTE}"
    return "\n".join(rows) + note


def _share(part: float, whole: float) -> str:
    return f"{100 * part / whole:.0f} %" if whole > 0 else "none"


def write_results(out_dir: str | Path, summaries: dict, policy, trials: int, seed: int,
                  deterministic: bool, extra: dict | None = None) -> dict:
    """Write results.json and results.md into out_dir; return the JSON document. `policy` is a
    `Policy` or anything with a `source` string (a planner)."""
    doc = {
        "scenarios": summaries,
        "policy": policy.source,
        "trials": trials,
        "seed": seed,
        "deterministic": deterministic,
        "versions": versions(),
        "device": device_info(),
        **(extra or {}),
    }
    out_dir = Path(out_dir)
    atomic_write_json(out_dir / "results.json", doc)
    atomic_write(out_dir / "results.md", (markdown_table(summaries) + "\n").encode())
    return doc


# ------------------------------------------------------------------------------------ CLI


def parse_scenarios(text: str) -> tuple[str, ...]:
    """The scenario names of a comma-separated `--scenarios` value; ValueError (one line) if one
    is unknown or none is given."""
    scenarios = tuple(s.strip() for s in text.split(",") if s.strip())
    if not scenarios or not all(map(registry.is_registered, scenarios)):
        raise ValueError(f"--scenarios must list names from {', '.join(registry.names())} (got {text!r})")
    return scenarios


def _parse(argv):
    p = argparse.ArgumentParser(prog="python -m mjxnav.evaluate", description=__doc__.split("\n\n")[0])
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--policy", help="run directory, policy.json/policy.npz or checkpoint")
    who.add_argument("--planner", choices=("privileged", "lidar"),
                     help="fly a reference planner of mjxnav.planners instead of a policy")
    p.add_argument("--scenarios", default=",".join(registry.names()),
                   help="comma-separated scenario names (default: all)")
    p.add_argument("--trials", type=int, default=100, help="trials per scenario (default 100)")
    p.add_argument("--seed", type=int, default=0, help="seed of the evaluation layouts and noise")
    p.add_argument("--out", default=None, help="output folder (default: POLICY_RUN_DIR/eval, or "
                   "eval-2, eval-3, ... beside it when eval/ already holds results; "
                   "eval-<planner> for a planner)")
    p.add_argument("--stochastic", action="store_true", help="sample actions instead of the mean")
    p.add_argument("--jitter-m", type=float, default=0.0, help="jitter start positions by +- this")
    p.add_argument("--backend", choices=("mjx", "rigid"), default=None,
                   help="physics backend (default: the policy's own; mjx for a planner)")
    p.add_argument("--perturb", action="append", default=[], metavar="NAME=VALUE",
                   help="fly under a perturbation (repeatable): NAME a field of "
                   "EnvConfig.randomization (" + ", ".join([*RANDOMIZATION_LIMITS, "lidar_ground_hits"])
                   + "), VALUE a fixed value or LOW:HIGH, a range drawn per trial; e.g. "
                   "lidar_noise=0.05 obs_latency=2 mass=0.15 gust=1.0 (see mjxnav.randomize); "
                   "they replace the ranges a policy was trained with, which apply otherwise "
                   "(--perturb off: none)")
    p.add_argument("--obs-frame", choices=FRAMES, default=None,
                   help="frame of the goal offset, velocity and action (EnvConfig.obs_frame; "
                   "default: the policy's own, world for a planner)")
    p.add_argument("--collision-prevention", default=None, metavar="DIST_M[:DELAY_S]",
                   help="fly through the LiDAR velocity limiter of mjxnav.safety (PX4's Collision "
                   "Prevention) stopping DIST_M from obstacles (measured from the LiDAR; "
                   "DELAY_S its CP_DELAY, default 0.4), or 'off' (default: the policy's own "
                   "setting, off for a planner)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    args = p.parse_args(argv)
    scenarios = parse_scenarios(args.scenarios)
    if args.trials < 1:
        raise ValueError(f"--trials must be >= 1 (got {args.trials})")
    if not (args.jitter_m >= 0 and math.isfinite(args.jitter_m)):
        raise ValueError(f"--jitter-m must be a finite number >= 0 (got {args.jitter_m})")
    args.randomization = parse_perturbations(args.perturb)
    args.collision_prevention = parse_collision_prevention(args.collision_prevention)
    return args, scenarios


def parse_collision_prevention(text: str | None) -> CollisionPreventionConfig | None:
    """--collision-prevention's value: None (not given), the limiter off ("off"), or on at
    "DIST_M" or "DIST_M:DELAY_S" with the other fields at their defaults. Raises a ValueError
    naming the option and the allowed values."""
    if text is None:
        return None
    if text.strip().lower() == "off":
        return CollisionPreventionConfig()
    dist_text, _, delay_text = text.partition(":")
    try:
        dist = float(dist_text)
        delay = float(delay_text) if delay_text else CollisionPreventionConfig.delay_s
    except ValueError:
        dist = delay = math.nan
    limit = LidarConfig().range_m
    if not (0 <= dist < limit and 0 <= delay <= 2):
        raise ValueError(f"--collision-prevention must be 'off', DIST_M or DIST_M:DELAY_S with "
                         f"DIST_M in [0, {limit:g}) m and DELAY_S in [0, 2] s (got {text!r})")
    return CollisionPreventionConfig(dist_m=dist, delay_s=delay)


def parse_perturbations(specs, base: RandomizationConfig | None = None) -> RandomizationConfig:
    """`base` (default: all off) with each "NAME=VALUE" or "NAME=LOW:HIGH" applied (VALUE
    fixes it: the range (VALUE, VALUE)); lidar_ground_hits takes 0/1 or true/false; "off"
    turns everything off. Raises a ValueError naming the option, the field and the allowed
    range."""
    cfg = base or RandomizationConfig()
    for spec in specs:
        name, sep, text = spec.partition("=")
        name = name.strip()
        if name == "off" and not sep:
            cfg = RandomizationConfig()
            continue
        if name == "lidar_ground_hits":
            value = {"1": True, "true": True, "0": False, "false": False}.get(text.strip().lower())
            if value is None:
                raise ValueError(f"--perturb lidar_ground_hits must be 0, 1, true or false (got {text!r})")
            cfg = dataclasses.replace(cfg, lidar_ground_hits=value)
            continue
        if not sep or name not in RANDOMIZATION_LIMITS:
            raise ValueError(f"--perturb must be NAME=VALUE with NAME one of "
                             f"{', '.join([*RANDOMIZATION_LIMITS, 'lidar_ground_hits'])} (got {spec!r})")
        integral = isinstance(RANDOMIZATION_LIMITS[name][0], int)
        low, _, high = text.partition(":")
        try:
            pair = tuple((int if integral else float)(x) for x in (low, high or low))
        except ValueError:
            kind = "a whole number" if integral else "a number"
            raise ValueError(f"--perturb {name} must be {kind} or LOW:HIGH (got {text!r})") from None
        check_randomization_range(name, pair, "--perturb ")
        cfg = dataclasses.replace(cfg, **{name: pair})
    return cfg


def _default_out(run_dir: Path) -> Path:
    """RUN_DIR/eval, or the first of eval-2, eval-3, ... when it already holds results."""
    for i in range(1, 10_000):
        out = run_dir / ("eval" if i == 1 else f"eval-{i}")
        if not (out / "results.json").exists():
            if i > 1:
                print(f"{run_dir / 'eval'} holds an earlier evaluation: writing {out} beside it "
                      "(--out to choose)", file=sys.stderr)
            return out
    raise ValueError(f"{run_dir} holds too many evaluations: pass --out")


def _check_writable(out: Path) -> None:
    """Create out and write a probe file in it: an unwritable output shows before the evaluation."""
    try:
        probe_writable(out)
    except OSError as e:
        raise OSError(f"output folder {out} is not writable: {e.strerror or e}") from None


def main(argv=None) -> int:
    try:
        args, scenarios = _parse(argv)
        if args.planner:
            from mjxnav import planners

            policy = planners.make(args.planner, EnvConfig(
                backend=args.backend or "mjx", randomization=args.randomization,
                obs_frame=args.obs_frame or "world",
                collision_prevention=args.collision_prevention or CollisionPreventionConfig()))
            out = Path(args.out or f"eval-{args.planner}")
        else:
            policy = load_policy(args.policy)
            if policy.note:
                print(policy.note, file=sys.stderr)
            if args.backend:
                policy = dataclasses.replace(
                    policy, env_config=dataclasses.replace(policy.env_config, backend=args.backend))
            if args.perturb:
                policy = dataclasses.replace(policy, env_config=dataclasses.replace(
                    policy.env_config, randomization=args.randomization))
            if args.obs_frame:
                policy = dataclasses.replace(policy, env_config=dataclasses.replace(
                    policy.env_config, obs_frame=args.obs_frame))
            if args.collision_prevention is not None:
                policy = dataclasses.replace(policy, env_config=dataclasses.replace(
                    policy.env_config, collision_prevention=args.collision_prevention))
            source = Path(args.policy)
            out = Path(args.out) if args.out else _default_out(source if source.is_dir() else source.parent)
        _check_writable(out)
    except (ValueError, CheckpointError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except SystemExit as e:  # argparse's own usage errors
        return int(e.code or 0)
    deterministic = not args.stochastic
    summaries, rollouts = evaluate(policy, scenarios, args.trials, args.seed, deterministic, args.jitter_m)
    extra = {"jitter_m": args.jitter_m, "backend": policy.env_config.backend,
             "obs_frame": policy.env_config.obs_frame,
             "collision_prevention": to_dict(policy.env_config.collision_prevention),
             "perturbation": to_dict(args.randomization)}
    if args.planner:
        extra["planner"] = policy.describe()
    try:
        write_results(out, summaries, policy, args.trials, args.seed, deterministic, extra)
        if not args.no_figures:
            from mjxnav import plots

            for name, rollout in rollouts.items():
                plots.evaluation_figures(rollout, name, out, policy.env_config)
                if np.any(np.asarray(rollout.outcome["failure_class"]) >= 0):
                    plots.save(plots.failures_figure(rollout, FAILURE_CLASSES, name,
                                                     policy.env_config.goal_radius_m),
                               out / f"{name}_failures.png")
    except OSError as e:
        print(f"error: cannot write the results to {out}: {e.strerror or e}", file=sys.stderr)
        return 2
    print(markdown_table(summaries))
    print(f"wrote {out / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
