"""Each reward term, jitted, against values computed by hand from Eq. 2-7 and Table 2."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxnav.task import rewards
from mjxnav.config import RewardConfig

CFG = RewardConfig()


def test_table2_weights():
    assert (CFG.k_dis, CFG.k_goal, CFG.k_leave, CFG.k_obs, CFG.k_step) == (2.5, 10, -3, -5, -3)
    assert CFG.k_v == -0.1 and CFG.k_a == -0.01 and CFG.speed_max_mps == 3.0


@pytest.mark.parametrize("prev,now,expected", [(5.0, 4.9, 2.5 * 0.1), (4.9, 5.0, 0.0), (3.0, 3.0, 0.0),
                                               (2.0, 0.5, 2.5 * 1.5)])
def test_distance_reward(prev, now, expected):
    got = jax.jit(rewards.distance_reward)(2.5, prev, now)
    np.testing.assert_allclose(got, expected, rtol=1e-6)


@pytest.mark.parametrize("speed,expected", [(2.0, 0.0), (3.0, 0.0), (3.5, -0.1 * 0.5), (5.0, -0.1 * 2.0)])
def test_speed_reward(speed, expected):
    np.testing.assert_allclose(jax.jit(rewards.speed_reward)(-0.1, speed, 3.0), expected, rtol=1e-6)


def test_acceleration_reward():
    got = jax.jit(rewards.acceleration_reward)(-0.01, jnp.array([1.0, -2.0]), jnp.array([0.5, 1.0]))
    np.testing.assert_allclose(got, -0.01 * (0.5 + 3.0), rtol=1e-6)


@pytest.mark.parametrize("entered,left,expected", [(True, False, 10.0), (False, True, -3.0),
                                                   (False, False, 0.0)])
def test_goal_reward(entered, left, expected):
    assert float(jax.jit(rewards.goal_reward)(10.0, -3.0, entered, left)) == expected


@pytest.mark.parametrize("collided,timeout,expected", [(True, False, -5.0), (False, True, -3.0),
                                                       (True, True, -5.0), (False, False, 0.0)])
def test_failure_reward(collided, timeout, expected):
    assert float(jax.jit(rewards.failure_reward)(-5.0, -3.0, collided, timeout)) == expected


def test_all_terms_on_random_inputs(fresh_seed):
    seed = fresh_seed
    rng = np.random.default_rng(seed)
    n = 256
    # float32 inputs, so that the float64 formulas below see exactly the values jax computes
    # on (R_dis is a difference: float64 inputs rounded to float32 would cost 1e-6 absolute).
    f32 = lambda a: np.asarray(a, np.float32).astype(np.float64)  # noqa: E731
    prev, now = f32(rng.uniform(0, 10, n)), f32(rng.uniform(0, 10, n))
    vel, prev_vel = f32(rng.normal(0, 3, (n, 2))), f32(rng.normal(0, 3, (n, 2)))
    entered, left = rng.random(n) < 0.3, rng.random(n) < 0.3
    collided, timeout = rng.random(n) < 0.3, rng.random(n) < 0.3
    clearance = f32(rng.uniform(-0.1, 0.6, n))
    f = jax.jit(jax.vmap(lambda *a: rewards.reward_terms(
        CFG, prev_dist_m=a[0], dist_m=a[1], velocity_xy=a[2], prev_velocity_xy=a[3],
        entered_first=a[4], left=a[5], collided=a[6], timed_out_unreached=a[7], clearance_m=a[8])))
    got = f(*(jnp.asarray(x) for x in (prev, now, vel, prev_vel, entered, left, collided, timeout,
                                       clearance)))
    assert set(got) == set(rewards.TERMS)
    speed = np.linalg.norm(vel, axis=-1)
    expected = {
        "dis": np.where(prev - now > 0, 2.5 * (prev - now), 0.0),
        "v": np.where(speed > 3.0, -0.1 * (speed - 3.0), 0.0),
        "a": -0.01 * np.abs(vel - prev_vel).sum(-1),
        "goal": 10.0 * entered - 3.0 * left,
        "ng": np.where(collided, -5.0, np.where(timeout, -3.0, 0.0)),
        "clear": np.zeros(n),  # k_clear = 0: the paper's reward
    }
    for k, v in expected.items():
        np.testing.assert_allclose(got[k], v, rtol=1e-5, atol=1e-6, err_msg=k)


def test_signed_distance_mode_charges_retreat():
    f = jax.jit(rewards.distance_reward, static_argnums=3)
    assert float(f(2.5, 4.0, 4.2, True)) == pytest.approx(-0.5)
    assert float(f(2.5, 4.2, 4.0, True)) == pytest.approx(0.5)
    assert float(f(2.5, 4.0, 4.2, False)) == 0.0
    # Out of the goal and back: approach mode pays the round trip, signed mode does not.
    path = np.array([0.2, 0.8, 1.6, 0.8, 0.2])
    approach = sum(float(f(2.5, a, b, False)) for a, b in zip(path[:-1], path[1:]))
    signed = sum(float(f(2.5, a, b, True)) for a, b in zip(path[:-1], path[1:]))
    assert approach == pytest.approx(2.5 * 1.4) and signed == pytest.approx(0.0, abs=1e-6)


@pytest.mark.parametrize("clearance,expected", [(0.6, 0.0), (0.3, 0.0), (0.15, -0.1 * 0.5),
                                                (0.0, -0.1), (-0.05, -0.1)])
def test_clearance_reward(clearance, expected):
    got = jax.jit(rewards.clearance_reward)(-0.1, clearance, 0.3)
    np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-9)


def test_clearance_term_on_random_inputs(fresh_seed):
    """R_clear with a nonzero weight and margin, against the formula by hand; the other terms
    are unchanged by it."""
    rng = np.random.default_rng(fresh_seed)
    k, margin = -rng.uniform(0.01, 1.0), rng.uniform(0.1, 1.0)
    cfg = RewardConfig(k_clear=k, clear_margin_m=margin)
    clearance = rng.uniform(-0.2, 1.5 * margin, 512)
    z2, z = jnp.zeros(2), jnp.zeros(())
    f = jax.jit(jax.vmap(lambda c: rewards.reward_terms(
        cfg, prev_dist_m=z + 3.0, dist_m=z + 2.9, velocity_xy=z2, prev_velocity_xy=z2,
        entered_first=False, left=False, collided=False, timed_out_unreached=False, clearance_m=c)))
    got = f(jnp.asarray(clearance))
    expected = k * np.minimum(1.0, np.maximum(0.0, (margin - clearance) / margin))
    np.testing.assert_allclose(got["clear"], expected, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(got["dis"], 2.5 * 0.1, rtol=1e-5)  # 0.1 m of progress, as without R_clear
    assert "k_clear" in rewards.WEIGHTS


def test_thresholds_may_differ_per_element(fresh_seed):
    """speed_max_mps and clear_margin_m passed through `weights` as arrays (one per environment
    or sweep member) replace the config's scalars element by element, as the weights do."""
    rng = np.random.default_rng(fresh_seed)
    n = 256
    f32 = lambda a: np.asarray(a, np.float32).astype(np.float64)  # noqa: E731
    vel = f32(rng.normal(0, 3, (n, 2)))
    clearance = f32(rng.uniform(-0.2, 1.5, n))
    w = {k: f32(np.full(n, v)) for k, v in rewards.weights_of(RewardConfig(k_clear=-0.2)).items()}
    w["speed_max_mps"] = f32(rng.uniform(0.5, 4.0, n))
    w["clear_margin_m"] = f32(rng.uniform(0.1, 1.2, n))
    z = np.zeros(n)
    f = jax.jit(jax.vmap(lambda v, c, ww: rewards.reward_terms(
        CFG, prev_dist_m=3.0, dist_m=3.0, velocity_xy=v, prev_velocity_xy=v, entered_first=False,
        left=False, collided=False, timed_out_unreached=False, clearance_m=c, weights=ww)))
    got = f(jnp.asarray(vel), jnp.asarray(clearance), {k: jnp.asarray(v) for k, v in w.items()})
    speed = np.linalg.norm(vel, axis=-1)
    np.testing.assert_allclose(got["v"], np.where(speed > w["speed_max_mps"],
                                                  -0.1 * (speed - w["speed_max_mps"]), z),
                               rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got["clear"], -0.2 * np.clip(1 - clearance / w["clear_margin_m"], 0, 1),
                               rtol=1e-5, atol=1e-6)
    assert (got["v"] < 0).any() and (got["v"] == 0).any()
    assert (got["clear"] < 0).any() and (got["clear"] == 0).any()


def test_clearance_ahead_takes_the_nearer(fresh_seed):
    """With `clearance_ahead_m` given, R_clear reads min(clearance now, clearance ahead), by hand
    on fresh random inputs; without it (or with the two equal) it is the plain R_clear."""
    rng = np.random.default_rng(fresh_seed)
    k, margin = -rng.uniform(0.01, 1.0), rng.uniform(0.1, 1.0)
    cfg = RewardConfig(k_clear=k, clear_margin_m=margin, clear_lookahead_s=0.3)
    now = rng.uniform(-0.2, 2.0 * margin, 512)
    ahead = rng.uniform(-0.2, 2.0 * margin, 512)
    z2, z = jnp.zeros(2), jnp.zeros(())

    def terms(c, a):
        return rewards.reward_terms(
            cfg, prev_dist_m=z + 3.0, dist_m=z + 2.9, velocity_xy=z2, prev_velocity_xy=z2,
            entered_first=False, left=False, collided=False, timed_out_unreached=False,
            clearance_m=c, clearance_ahead_m=a)

    got = jax.jit(jax.vmap(terms))(jnp.asarray(now), jnp.asarray(ahead))["clear"]
    expected = k * np.clip(1 - np.minimum(now, ahead) / margin, 0, 1)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-7)
    assert np.any(ahead < now) and np.any(ahead > now)
    same = jax.jit(jax.vmap(terms))(jnp.asarray(now), jnp.asarray(now))["clear"]
    np.testing.assert_allclose(same, k * np.clip(1 - now / margin, 0, 1), rtol=1e-5, atol=1e-7)
    assert "clear_lookahead_s" in rewards.WEIGHTS


@pytest.mark.parametrize("value", [-0.1, 2.5, float("nan")])
def test_clearance_look_ahead_is_checked(value):
    with pytest.raises(ValueError, match="env.reward.clear_lookahead_s"):
        RewardConfig(clear_lookahead_s=value)


@pytest.mark.parametrize("field,value", [("k_clear", 0.1), ("clear_margin_m", 0.0)])
def test_clearance_settings_are_checked(field, value):
    with pytest.raises(ValueError, match=f"env.reward.{field}"):
        RewardConfig(**{field: value})
