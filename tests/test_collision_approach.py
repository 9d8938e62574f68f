"""experiments.collision_approach: contact speed, closing speed and warning time of collisions,
on hand-built straight flights into Table 3's obstacles, against hand computation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import collision_approach as ca
from mjxnav.sim import arena
from mjxnav import evaluation
from mjxnav.config import EnvConfig

CFG = EnvConfig()
DT = CFG.control_period_s
RV = CFG.arena.vehicle_radius_m


def straight_flight(layout, start, velocity, clearance_fn, steps=400):
    """Positions of a constant-velocity flight from `start` (2,) until the footprint's clearance
    (`clearance_fn` of xy) falls below 0 (inclusive), the rest padded as not alive."""
    xy = np.asarray(start, float) + np.asarray(velocity, float) * DT * np.arange(1, steps + 1)[:, None]
    clear = np.array([clearance_fn(p) for p in xy])
    hit = int(np.argmax(clear < 0))
    assert clear[hit] < 0 and hit > 0
    alive = np.arange(steps) <= hit
    pos = np.concatenate([xy, np.ones((steps, 1))], axis=1)
    vel = np.tile(np.append(velocity, 0.0), (steps, 1))
    return pos, vel, alive, clear, hit


def rollout_of(layout, flights):
    layouts = jax.tree.map(lambda x: jnp.stack([x] * len(flights)), layout)
    pos = np.stack([f[0] for f in flights], axis=1)
    vel = np.stack([f[1] for f in flights], axis=1)
    alive = np.stack([f[2] for f in flights], axis=1)
    n = len(flights)
    outcome = {"success": np.zeros(n), "collision": np.ones(n), "reached": np.zeros(n)}
    ro = evaluation.Rollout(layouts=layouts, position=jnp.asarray(pos, jnp.float32),
                    velocity=jnp.asarray(vel, jnp.float32), alive=jnp.asarray(alive),
                    ranges=jnp.zeros((pos.shape[0], 417)), outcome=outcome)
    classes, _ = evaluation.classify(ro, CFG)
    return ro.replace(outcome={**outcome, "failure_class": np.asarray(classes)})


@pytest.mark.slow
def test_head_on_and_grazing_cylinder_collisions(fresh_seed):
    """env1's cylinders at (0.25, 0) and (0.25, 0.6), r = 0.3: one flight straight at the first
    (closing speed = speed), one along y = -0.45 that clips it (closing speed = speed times the
    cosine of the angle to its center at contact)."""
    rng = np.random.default_rng(fresh_seed)
    layout = arena.scenario("env1")
    center = np.array([0.25, 0.0])

    def clear(p):
        d = np.linalg.norm(np.asarray(layout.cyl_center)[:2] - p, axis=-1) - 0.3
        return d.min() - RV

    s1, s2 = rng.uniform(0.5, 3.0, 2)
    head = straight_flight(layout, [-2.0, 0.0], [s1, 0.0], clear)
    graze = straight_flight(layout, [-2.0, -0.45], [s2, 0.0], clear)
    got = ca.approach_stats(rollout_of(layout, [head, graze]), CFG, warn_m=1.0)
    cyl = got["collision_cylinder"]
    assert cyl["collisions"] == 2 and got["all"]["collisions"] == 2
    speeds = sorted([s1, s2])
    np.testing.assert_allclose(cyl["contact_speed_mps_p10_p50_p90"][1], np.mean(speeds), rtol=1e-4)

    p_g = graze[0][graze[4], :2]
    u = (center - p_g) / np.linalg.norm(center - p_g)
    closing_graze = s2 * u[0]
    np.testing.assert_allclose(np.quantile([s1, closing_graze], 0.5),
                               cyl["closing_speed_mps_p10_p50_p90"][1], rtol=1e-4)
    warn = [DT * (f[4] - max(t for t in range(f[4]) if f[3][t] >= 1.0)) for f in (head, graze)]
    np.testing.assert_allclose(cyl["warning_s_p10_p50_p90"][1], np.mean(warn), rtol=1e-4)
    assert cyl["graze_share"] == (0.5 if closing_graze < 0.5 * s2 else 0.0)
    assert cyl["after_gap_share"] == 0.0 and cyl["after_reach_share"] == 0.0


@pytest.mark.slow
def test_wall_collision_closing_speed_and_after_gap(fresh_seed):
    """env2's interior wall at x = 0.5 (thickness 0.2) with the gap at y in [-0.5, 1.0]: a flight
    at an angle into its solid part below the gap; the closing speed is the x-component (the
    wall's normal), and the flight never reached the goal's side."""
    rng = np.random.default_rng(fresh_seed)
    layout = arena.scenario("env2")
    t = CFG.arena.wall_thickness_m
    vx = rng.uniform(0.5, 2.5)
    vy = vx * rng.uniform(-0.3, 0.3)

    def clear(p):
        return float(arena.distance_to_obstacles(layout, jnp.asarray(p, jnp.float32))) - RV

    flight = straight_flight(layout, [-1.0, -1.5], [vx, vy], clear)
    x_hit = flight[0][flight[4], 0]
    assert x_hit < 0.5 - t / 2  # hit the near face, below the gap
    got = ca.approach_stats(rollout_of(layout, [flight]), CFG)
    wall = got["collision_wall"]
    assert wall["collisions"] == 1
    np.testing.assert_allclose(wall["contact_speed_mps_p10_p50_p90"][1], np.hypot(vx, vy), rtol=1e-4)
    np.testing.assert_allclose(wall["closing_speed_mps_p10_p50_p90"][1], vx, rtol=1e-4)
    assert wall["after_gap_share"] == 0.0


@pytest.mark.parametrize("args,field", [(["--trials", "0"], "--trials"), (["--warn-m", "-1"], "--warn-m"),
                                        ([], "policy")])
def test_bad_input_is_one_line(tmp_path, capsys, args, field):
    code = ca.main(["--policy", str(tmp_path / "missing"), "--out", str(tmp_path / "o"), *args])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and field in err
