"""LiDAR: hand-computed cases and parity with C MuJoCo's mj_ray on the exported MJCF."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjxnav.sim import arena
from mjxnav.sim import lidar
from mjxnav.config import ArenaConfig, LidarConfig

CFG = ArenaConfig()
CENTER = 208  # the forward beam of 417


def _layout(walls=(), cylinders=()):
    """An otherwise empty layout with walls (cx, cy, hx, hy, yaw) and cylinders (cx, cy, r)."""
    lay = arena.empty_layout(CFG)
    for i, (cx, cy, hx, hy, yaw) in enumerate(walls):
        lay = lay.replace(wall_center=lay.wall_center.at[i].set(jnp.array([cx, cy])),
                          wall_half=lay.wall_half.at[i].set(jnp.array([hx, hy])),
                          wall_yaw=lay.wall_yaw.at[i].set(yaw), wall_valid=lay.wall_valid.at[i].set(True))
    for i, (cx, cy, r) in enumerate(cylinders):
        lay = lay.replace(cyl_center=lay.cyl_center.at[i].set(jnp.array([cx, cy])),
                          cyl_radius=lay.cyl_radius.at[i].set(r), cyl_valid=lay.cyl_valid.at[i].set(True))
    return lay


def test_beam_order_and_angles():
    ang = np.rad2deg(np.asarray(lidar.beam_angles()))
    assert ang.shape == (417,)
    np.testing.assert_allclose(ang[[0, CENTER, 416]], [-135.0, 0.0, 135.0], atol=1e-4)
    np.testing.assert_allclose(np.diff(ang), 270.0 / 416, atol=1e-4)
    # Counter-clockwise: a cylinder on the left (+y) is seen by a beam of positive angle.
    r = np.asarray(lidar.scan(_layout(cylinders=[(0.0, 2.0, 0.2)]), jnp.zeros(2), 0.0))
    assert np.isclose(ang[np.argmin(r)], 90.0, atol=0.7)
    np.testing.assert_allclose(r.min(), 1.8, atol=1e-3)  # the nearest beam is 0.2 deg off
    # The heading rotates the fan: facing +y, the same cylinder is straight ahead.
    r = np.asarray(lidar.scan(_layout(cylinders=[(0.0, 2.0, 0.2)]), jnp.zeros(2), jnp.pi / 2))
    np.testing.assert_allclose(r[CENTER], 1.8, atol=1e-5)


def test_nothing_in_range_reads_max():
    r = lidar.scan(_layout(cylinders=[(6.0, 0.0, 0.5)]), jnp.zeros(2), 0.0)
    np.testing.assert_array_equal(r, 5.0)
    assert float(lidar.utilization(r)) == 0.0


def test_wall_at_known_distance():
    # A wall whose near face is at x = 2.9, straight ahead; oblique beams are longer by 1/cos.
    r = np.asarray(lidar.scan(_layout(walls=[(3.0, 0.0, 0.1, 4.0, 0.0)]), jnp.zeros(2), 0.0))
    np.testing.assert_allclose(r[CENTER], 2.9, atol=1e-5)
    ang = np.asarray(lidar.beam_angles())
    near = np.abs(ang) < np.arccos(2.9 / 5.0) - 1e-3
    np.testing.assert_allclose(r[near], 2.9 / np.cos(ang[near]), rtol=1e-5)
    assert np.all(r[np.abs(ang) > np.pi / 2] == 5.0)  # behind the wall's plane: nothing
    # A yawed wall: a 45-degree slab through (2, 0), ahead of the origin.
    r = lidar.scan(_layout(walls=[(2.0, 0.0, 0.05, 3.0, np.pi / 4)]), jnp.zeros(2), 0.0)
    np.testing.assert_allclose(r[CENTER], 2.0 - 0.05 * np.sqrt(2), atol=1e-5)


def test_beam_through_the_gap():
    lay = arena.scenario("6x6")  # interior wall at x = 1, opening y in [0.5, 2.0]
    r = np.asarray(lidar.scan(lay, jnp.array([0.0, 1.25]), 0.0))
    np.testing.assert_allclose(r[CENTER], 3.0, atol=1e-5)  # through the gap to the far wall
    r = np.asarray(lidar.scan(lay, jnp.array([0.0, -1.0]), 0.0))
    np.testing.assert_allclose(r[CENTER], 1.0 - CFG.wall_thickness_m / 2, atol=1e-5)


def test_cylinder_hit_and_tangent_miss():
    r = lidar.scan(_layout(cylinders=[(2.0, 0.0, 0.3)]), jnp.zeros(2), 0.0)
    np.testing.assert_allclose(r[CENTER], 1.7, atol=1e-5)
    # Just off tangent: the forward beam passes the cylinder at 0.3 + 1e-3 m and misses.
    r = lidar.scan(_layout(cylinders=[(2.0, 0.301, 0.3)]), jnp.zeros(2), 0.0)
    assert float(r[CENTER]) == 5.0
    # Just inside tangent: it grazes, near the cylinder's closest point.
    r = lidar.scan(_layout(cylinders=[(2.0, 0.299, 0.3)]), jnp.zeros(2), 0.0)
    assert abs(float(r[CENTER]) - 2.0) < 0.05


def test_invalid_slots_are_ignored():
    lay = _layout(cylinders=[(2.0, 0.0, 0.3)])
    lay = lay.replace(cyl_valid=lay.cyl_valid.at[0].set(False))
    np.testing.assert_array_equal(lidar.scan(lay, jnp.zeros(2), 0.0), 5.0)


def test_config_beams_fov_range():
    cfg = LidarConfig(num_beams=5, fov_deg=360.0, range_m=10.0)
    ang = np.rad2deg(np.asarray(lidar.beam_angles(cfg)))
    np.testing.assert_allclose(ang, [-180, -90, 0, 90, 180], atol=1e-4)
    r = lidar.scan(_layout(cylinders=[(8.0, 0.0, 1.0)]), jnp.zeros(2), 0.0, cfg)
    np.testing.assert_allclose(r, [10, 10, 7, 10, 10], atol=1e-5)
    assert lidar.scan(arena.empty_layout(), jnp.zeros(2), 0.0, LidarConfig(num_beams=1)).shape == (1,)


@pytest.mark.parametrize("kwargs,field", [
    (dict(num_beams=0), "num_beams"), (dict(fov_deg=0.0), "fov_deg"), (dict(fov_deg=400.0), "fov_deg"),
    (dict(range_m=-1.0), "range_m"), (dict(dropout_prob=1.5), "dropout_prob"),
])
def test_bad_config_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        lidar.scan(arena.empty_layout(), jnp.zeros(2), 0.0, LidarConfig(**kwargs))


def test_noise_is_seeded_and_off_by_default():
    lay = arena.scenario("6x6")
    clean = lidar.scan(lay, lay.start, 0.0)
    np.testing.assert_array_equal(lidar.scan(lay, lay.start, 0.0, key=jax.random.PRNGKey(0)), clean)
    cfg = LidarConfig(noise_std_m=0.05, dropout_prob=0.1)
    a = lidar.scan(lay, lay.start, 0.0, cfg, key=jax.random.PRNGKey(1))
    b = lidar.scan(lay, lay.start, 0.0, cfg, key=jax.random.PRNGKey(1))
    np.testing.assert_array_equal(a, b)
    assert 0.0 < float(jnp.std(a - clean)) < 1.0
    assert float(jnp.min(a)) >= 0.0 and float(jnp.max(a)) <= 5.0


def test_jit_vmap_shapes():
    keys = jax.random.split(jax.random.PRNGKey(0), 8)
    lays = jax.vmap(lambda k: arena.scenario("random", k))(keys)
    r = jax.jit(jax.vmap(lidar.scan))(lays, lays.start, jnp.zeros(8))
    assert r.shape == (8, 417) and bool(jnp.all(jnp.isfinite(r)))


def _random_walls(rng, lay, n):
    """Add n randomly placed, randomly yawed boxes to the free wall slots of a layout."""
    free = np.flatnonzero(~np.asarray(lay.wall_valid))[:n]
    lo, hi = np.asarray(lay.bounds)
    for i in free:
        lay = lay.replace(
            wall_center=lay.wall_center.at[i].set(jnp.asarray(rng.uniform(lo, hi), jnp.float32)),
            wall_half=lay.wall_half.at[i].set(jnp.asarray(rng.uniform(0.05, 1.0, 2), jnp.float32)),
            wall_yaw=lay.wall_yaw.at[i].set(rng.uniform(-np.pi, np.pi)),
            wall_valid=lay.wall_valid.at[i].set(True))
    return lay


def _mj_ray_scan(model, data, origin_xy, yaw, height, body_exclude):
    geomgroup = np.zeros(6, np.uint8)
    geomgroup[arena.OBSTACLE_GROUP] = 1
    geomid = np.zeros(1, np.int32)
    out = []
    for a in yaw + np.asarray(lidar.beam_angles(), np.float64):
        d = mujoco.mj_ray(model, data, np.array([*origin_xy, height]), np.array([np.cos(a), np.sin(a), 0.0]),
                          geomgroup, 1, body_exclude, geomid)
        out.append(5.0 if d < 0 or d > 5.0 else d)
    return np.array(out)


def test_parity_with_mj_ray(fresh_seed):
    seed = fresh_seed
    rng = np.random.default_rng(seed)
    scan = jax.jit(lidar.scan)
    worst = 0.0
    for trial in range(12):
        name = ("random", "6x6", "12x12", "env1")[trial % 4]
        lay = arena.scenario(name, jax.random.PRNGKey(int(rng.integers(2**31))))
        lay = _random_walls(rng, lay, 2)
        model = mujoco.MjModel.from_xml_string(arena.to_mjcf(lay))
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, arena.VEHICLE_BODY)
        lo, hi = np.asarray(lay.bounds)
        poses = 0
        while poses < 4:
            xy = rng.uniform(lo, hi)
            if float(arena.distance_to_obstacles(lay, jnp.asarray(xy, jnp.float32))) < 0.05:
                continue
            yaw = rng.uniform(-np.pi, np.pi)
            ours = np.asarray(scan(lay, jnp.asarray(xy, jnp.float32), jnp.float32(yaw)))
            ref = _mj_ray_scan(model, data, np.asarray(xy, np.float32), np.float32(yaw), 1.0, body)
            err = np.abs(ours - ref)
            # A beam within float32 rounding (about 1e-7 m) of a cylinder's tangent or a box's
            # corner may hit in one and miss in the other: such a beam must agree with mj_ray
            # turned by 1e-6 rad either way, and there are at most two of them a pose.
            grazing = np.flatnonzero(err >= 1e-4)
            if 0 < grazing.size <= 2:
                turned = [_mj_ray_scan(model, data, np.asarray(xy, np.float32), np.float32(yaw) + s, 1.0, body)
                          for s in (-1e-6, 1e-6)]
                near = np.min([np.abs(ours - r) for r in turned], axis=0)
                err[grazing] = near[grazing]
            worst = max(worst, float(err.max()))
            assert err.max() < 1e-4, (name, xy, yaw, int(err.argmax()), ours[err.argmax()], ref[err.argmax()])
            poses += 1
    print(f"worst |scan - mj_ray| = {worst:.2e} m")
