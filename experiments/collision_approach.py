"""How a policy's collisions happen: the speed at contact and the warning it had.

    python -m experiments.collision_approach --policy runs/RUN --trials 1000 --out DIR

Flies the policy (its mean action) on held-out layouts of a scenario, exactly as
`python -m mjxnav.evaluate` does (same layouts for the same --scenario, --trials and --seed),
and for every collision, grouped by its failure class (`mjxnav.evaluate.FAILURE_CLASSES`),
measures:

- **contact speed**: the horizontal speed (m/s) at the step of the collision;
- **closing speed**: its component toward the obstacle hit (toward the contact point of a wall,
  toward the center of a cylinder), m/s; a closing speed well under the contact speed is a
  graze, a flight past the obstacle that clips it;
- **warning time**: how long (s) the obstacle hit had been within `--warn-m` (1 m by default)
  of the vehicle's footprint before the contact, counted back from the contact over the
  steps it stayed that close;
- **after the gap**: the share of these collisions that came after the vehicle had reached the
  goal's side of the interior wall; **after a reach**: after having entered the goal radius.

A policy that hits cylinders at 2.5 m/s with 0.3 s of warning has a different problem (too
fast for its controller's braking) from one that drifts into them at 0.5 m/s (it did not see
them, or did not care). Writes results.json (every figure, per class, with the policy and the
layouts it flew) and results.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments import common
from mjxnav.errors import check_count
from mjxnav import evaluation
from mjxnav.cli import evaluate as evaluate_cli
from mjxnav.learn.checkpoint import CheckpointError, atomic_write, atomic_write_json, load_policy
from mjxnav.config import ArenaConfig
from mjxnav.sim.layout import _box_sdf, obstacle_distances

COLLISION_CLASSES = tuple(c for c in evaluation.FAILURE_CLASSES if c.startswith("collision_"))
WARN_M = 1.0


def _obstacle_clearance(layout, xy):
    """(walls + cylinders,) the distance from xy (2,) to each obstacle's surface (inf for
    parked slots), walls first, and the direction toward each (unit, (., 2))."""
    d_wall, d_cyl = obstacle_distances(layout, xy)
    # toward a wall: minus the SDF's gradient (taken by autodiff); toward a cylinder: its center
    grad = jax.vmap(jax.grad(_box_sdf), in_axes=(None, 0, 0, 0))(
        xy, layout.wall_center, layout.wall_half, layout.wall_yaw)
    toward_wall = -grad
    toward_cyl = layout.cyl_center - xy
    toward = jnp.concatenate([toward_wall, toward_cyl], axis=0)
    toward = toward / jnp.maximum(jnp.linalg.norm(toward, axis=-1, keepdims=True), 1e-9)
    return jnp.concatenate([d_wall, d_cyl]), toward


@jax.jit
def _approach(layouts, position, velocity, alive, vehicle_radius_m, warn_m, dt_s):
    """Per trial: contact speed, closing speed, warning time (s), whether the vehicle was on the
    goal's side of the interior wall before the contact. position, velocity (T, N, 3), alive
    (T, N); the collision is the last alive step."""

    def one(layout, pos, vel, live):
        last = jnp.maximum(jnp.sum(live) - 1, 0)
        xy_t = pos[:, :2]
        d, _ = jax.vmap(lambda p: _obstacle_clearance(layout, p))(xy_t)  # (T, O)
        d_end, toward = _obstacle_clearance(layout, xy_t[last])
        hit = jnp.argmin(d_end)
        v = vel[last, :2]
        speed = jnp.linalg.norm(v)
        closing = v @ toward[hit]
        near = (d[:, hit] - vehicle_radius_m < warn_m) & live
        # the run of consecutive near steps that ends at the contact
        t = jnp.arange(pos.shape[0])
        far_before = jnp.where(~near & (t < last), t, -1)
        warning = (last - jnp.max(far_before)) * dt_s
        side = jnp.sign(layout.goal[0] - layout.gap[0])
        beyond = (pos[:, 0] - layout.gap[0]) * side > 0.0
        passed = jnp.any(beyond & live) & layout.has_gap
        return speed, closing, warning, passed

    return jax.vmap(one, in_axes=(0, 1, 1, 1))(layouts, position, velocity, alive)


def approach_stats(rollout: evaluation.Rollout, env_config, warn_m: float = WARN_M) -> dict:
    """{class: figures} over the rollout's collisions (see the module docstring); `rollout`
    from `mjxnav.evaluate.run_trials` (its outcome holds `failure_class`), or hand-built with
    outcome collision, reached and failure_class."""
    o = {k: np.asarray(v) for k, v in rollout.outcome.items()}
    speed, closing, warning, passed = (np.asarray(a) for a in _approach(
        rollout.layouts, jnp.asarray(rollout.position), jnp.asarray(rollout.velocity),
        jnp.asarray(rollout.alive), env_config.arena.vehicle_radius_m, warn_m,
        env_config.control_period_s))
    n = len(o["failure_class"])
    out = {}
    for cls in ("all", *COLLISION_CLASSES):
        if cls == "all":
            mask = o["collision"] > 0
        else:
            mask = o["failure_class"] == evaluation.FAILURE_CLASSES.index(cls)
        k = int(mask.sum())
        if k == 0:
            out[cls] = {"collisions": 0, "share_of_trials": 0.0}
            continue
        q = lambda a: [float(x) for x in np.quantile(a[mask], [0.1, 0.5, 0.9])]  # noqa: E731
        out[cls] = {
            "collisions": k, "share_of_trials": k / n,
            "contact_speed_mps_p10_p50_p90": q(speed),
            "closing_speed_mps_p10_p50_p90": q(closing),
            "graze_share": float(np.mean(closing[mask] < 0.5 * speed[mask])),
            "warning_s_p10_p50_p90": q(warning),
            "after_gap_share": float(np.mean(passed[mask])),
            "after_reach_share": float(np.mean(o["reached"][mask] > 0)),
        }
    return out


def markdown(stats: dict, warn_m: float) -> str:
    lines = [f"| collisions | share of trials | contact speed m/s (p10 / p50 / p90) | closing speed "
             f"m/s (p50) | grazes | warning s within {warn_m:g} m (p10 / p50 / p90) | after the gap "
             "| after a reach |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for cls, s in stats.items():
        if not s["collisions"]:
            continue
        sp, cl, wa = (s[k] for k in ("contact_speed_mps_p10_p50_p90",
                                     "closing_speed_mps_p10_p50_p90", "warning_s_p10_p50_p90"))
        lines.append(f"| {cls.removeprefix('collision_')} ({s['collisions']}) | "
                     f"{100 * s['share_of_trials']:.1f} % | {sp[0]:.2f} / {sp[1]:.2f} / {sp[2]:.2f} | "
                     f"{cl[1]:.2f} | {100 * s['graze_share']:.0f} % | "
                     f"{wa[0]:.2f} / {wa[1]:.2f} / {wa[2]:.2f} | {100 * s['after_gap_share']:.0f} % | "
                     f"{100 * s['after_reach_share']:.0f} % |")
    return "\n".join(lines) + (
        "\n\nA graze: closing speed under half the contact speed. Warning: the time the obstacle "
        f"hit had been within {warn_m:g} m of the footprint before the contact.\n")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.collision_approach",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", required=True, help="a run folder, policy.npz or checkpoint")
    p.add_argument("--scenario", default="random")
    p.add_argument("--trials", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--warn-m", type=float, default=WARN_M)
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    try:
        check_count(a.trials, "--trials", 1, common.MAX_TRIALS)
        check_count(a.seed, "--seed", 0)
        if not 0 < a.warn_m <= 5:
            raise ValueError(f"--warn-m must be in (0, 5] m (got {a.warn_m})")
        policy = load_policy(a.policy)
        evaluate_cli.parse_scenarios(a.scenario)
    except (CheckpointError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    summaries, rollouts = evaluation.evaluate(policy, scenarios=(a.scenario,), trials=a.trials, seed=a.seed)
    # the environment `evaluate` flew: the policy's own, on the standard arena settings
    env_config = dataclasses.replace(policy.env_config, arena=ArenaConfig())
    stats = approach_stats(rollouts[a.scenario], env_config, a.warn_m)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    s = summaries[a.scenario]
    head = (f"{a.scenario}, {a.trials} trials (seed {a.seed}), policy `{a.policy}`: success "
            f"{100 * s['success_rate']:.1f} %, collisions {100 * s['collision_rate']:.1f} %.\n\n")
    atomic_write_json(out / "results.json", {
        "policy": str(a.policy), "scenario": a.scenario, "trials": a.trials, "seed": a.seed,
        "warn_m": a.warn_m, "success_rate": s["success_rate"],
        "collision_rate": s["collision_rate"], "classes": stats,
        "versions": evaluation.versions(), "device": evaluation.device_info()})
    atomic_write(out / "results.md", (head + markdown(stats, a.warn_m)).encode())
    print(head + markdown(stats, a.warn_m))
    return 0


if __name__ == "__main__":
    sys.exit(main())
