"""The five reward terms of the paper's Equation 2, and one optional term, as named terms times
named weights.

Each term is a pure jittable function of scalars; `reward_terms` returns them all by name so
the environment can log `reward/<term>` and sum them. Weights come from `RewardConfig`
(Table 2, with k_v and k_a stored negative: the text calls them penalties).

Choices where the paper is silent:
- R_goal pays k_goal on the *first* entry into the goal radius only; paying it on every entry
  would let a policy farm +10 - 3 = +7 per in-and-out cycle. Leaving after having reached the
  goal costs k_leave each time.
- `RewardConfig.distance_mode = "approach"` is Eq. 3 as printed. It pays every approach and
  never charges a retreat, so flying out of the goal radius and back in earns
  k_dis * excursion + k_leave, positive beyond 1.2 m: a policy that maximizes it leaves the
  goal again and again (and before the goal, zig-zagging farms it). "signed" charges retreats
  too, which makes hovering at the goal optimal; the `cpu` preset uses it, the `gpu` preset
  its "path" form (the signed change of the shortest path's length through the gap), the
  `paper` preset keeps Eq. 3.
- R_ng pays k_obs on collision and k_step on the episode's last step if the goal was never
  reached; a collision on the last step counts as a collision only.

Not in the paper: R_clear (`clearance_reward`, weight k_clear, 0 by default) charges every step
flown within `RewardConfig.clear_margin_m` of an obstacle, in proportion to how close. Eq. 2
charges only the collision, once; R_clear prices the near misses that lead to one. With
`RewardConfig.clear_lookahead_s` > 0 it reads the nearer of the clearance now and the clearance
of the point the present velocity reaches in that time (`clearance_ahead_m`), so it also
prices a fast approach that has not come within the margin yet.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mjxnav.config import RewardConfig

TERMS = ("dis", "v", "a", "goal", "ng", "clear")
"""Names of the terms, logged as reward/<name>."""

WEIGHTS = ("k_dis", "k_v", "k_a", "k_goal", "k_leave", "k_obs", "k_step", "k_clear",
           "speed_max_mps", "clear_margin_m", "clear_lookahead_s")
"""The fields of `RewardConfig` that may be arrays (per environment, or per sweep member): the
weights, and the thresholds R_v and R_clear read (speed_max_mps, clear_margin_m,
clear_lookahead_s)."""


def weights_of(cfg: RewardConfig) -> dict[str, jax.Array]:
    """The `WEIGHTS` fields of `cfg` as float32 scalars, keyed by name."""
    return {k: jnp.asarray(getattr(cfg, k), jnp.float32) for k in WEIGHTS}


def distance_reward(k_dis, prev_dist_m, dist_m, signed: bool = False):
    """Eq. 3: k_dis * (Dis_{t-1} - Dis_t) while approaching the goal, else 0.

    With `signed`, moving away costs as much as approaching pays (potential-based shaping,
    Ng et al. 1999): the episode's total is then k_dis * (Dis_0 - Dis_T) whatever the path.
    """
    progress = prev_dist_m - dist_m
    return k_dis * progress if signed else jnp.where(progress > 0, k_dis * progress, 0.0)


def speed_reward(k_v, speed_mps, speed_max_mps):
    """Eq. 4: k_v * (v - speed_max) when the horizontal speed exceeds speed_max, else 0."""
    return jnp.where(speed_mps > speed_max_mps, k_v * (speed_mps - speed_max_mps), 0.0)


def acceleration_reward(k_a, velocity_xy, prev_velocity_xy):
    """Eq. 5: k_a * (|vx(t) - vx(t-1)| + |vy(t) - vy(t-1)|); velocities (2,) in m/s."""
    return k_a * jnp.sum(jnp.abs(velocity_xy - prev_velocity_xy), axis=-1)


def goal_reward(k_goal, k_leave, entered_first, left):
    """Eq. 6: k_goal on first entering the goal radius, k_leave on leaving it after a reach."""
    return jnp.where(entered_first, k_goal, 0.0) + jnp.where(left, k_leave, 0.0)


def failure_reward(k_obs, k_step, collided, timed_out_unreached):
    """Eq. 7: k_obs on collision; k_step at the step limit if the goal was never reached."""
    return jnp.where(collided, k_obs, jnp.where(timed_out_unreached, k_step, 0.0))


def clearance_reward(k_clear, clearance_m, margin_m):
    """k_clear * (1 - clearance / margin), clipped to [0, 1]: k_clear at contact (or overlap),
    0 from `margin_m` of clearance on. Not in the paper (see the module docstring)."""
    return k_clear * jnp.clip(1.0 - clearance_m / margin_m, 0.0, 1.0)


def reward_terms(cfg: RewardConfig, *, prev_dist_m, dist_m, velocity_xy, prev_velocity_xy,
                 entered_first, left, collided, timed_out_unreached, clearance_m,
                 clearance_ahead_m=None, weights: dict | None = None) -> dict[str, jax.Array]:
    """All terms by name (`TERMS`); their sum is the step's reward (Eq. 2, plus R_clear).

    `clearance_m` is the footprint's distance to the nearest obstacle
    (`mjxnav.task.env.footprint_clearance`). `weights` (keyed by `WEIGHTS`, scalars or arrays)
    replaces cfg's weights and thresholds when given; cfg still sets distance_mode. With
    distance_mode "path" the distances passed in are path lengths
    (`mjxnav.arena.path_distance`), and R_dis is signed. R_clear comes last in `TERMS`, so with
    k_clear = 0 the summed reward is bit for bit Eq. 2's. `clearance_ahead_m`, when given, is the
    footprint's clearance at the look-ahead point (`mjxnav.task.env.step_outcome` computes it at
    position + velocity * clear_lookahead_s); R_clear then reads the smaller of the two, which
    with a look-ahead of 0 is `clearance_m` itself.
    """
    w = weights if weights is not None else {k: getattr(cfg, k) for k in WEIGHTS}
    speed = jnp.linalg.norm(velocity_xy, axis=-1)
    signed = cfg.distance_mode in ("signed", "path")
    return {
        "dis": distance_reward(w["k_dis"], prev_dist_m, dist_m, signed),
        "v": speed_reward(w["k_v"], speed, w["speed_max_mps"]),
        "a": acceleration_reward(w["k_a"], velocity_xy, prev_velocity_xy),
        "goal": goal_reward(w["k_goal"], w["k_leave"], entered_first, left),
        "ng": failure_reward(w["k_obs"], w["k_step"], collided, timed_out_unreached),
        "clear": clearance_reward(w["k_clear"], clearance_m if clearance_ahead_m is None
                                  else jnp.minimum(clearance_m, clearance_ahead_m),
                                  w["clear_margin_m"]),
    }
