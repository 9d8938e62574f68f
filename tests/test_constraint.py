"""The collision budget (mjxnav.learn.constraint): the multiplier's step and charge against hand
computation with fresh random inputs, and its path through the PPO trainer on the toy env."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxnav.config import ConfigError, PPOConfig, TrainConfig
from mjxnav.learn import constraint
from mjxnav.learn.ppo import make_train
from helpers.seeds import fresh_rng
from helpers.toy_env import ToyEnv


def test_off_adds_no_state():
    assert constraint.init(PPOConfig()) is None
    assert constraint.update(None, jnp.float32(0.5), PPOConfig()) is None
    r = jnp.arange(3.0)
    assert constraint.penalize(r, jnp.ones(3), None) is r


def test_charge_and_step_by_hand():
    rng, seed = fresh_rng()
    budget, lr, top = rng.uniform(0, 0.1), rng.uniform(0.5, 20), rng.uniform(5, 60)
    start = rng.uniform(0, top)
    ppo = PPOConfig(collision_budget=budget, collision_multiplier_lr=lr,
                    collision_multiplier_max=top, collision_multiplier_init=start)
    c = constraint.init(ppo)
    assert float(c.multiplier) == pytest.approx(start, rel=1e-6)
    rewards = rng.normal(size=(7, 5)).astype(np.float32)
    hits = (rng.random((7, 5)) < 0.2).astype(np.float32)
    np.testing.assert_allclose(constraint.penalize(jnp.asarray(rewards), jnp.asarray(hits), c),
                               rewards - start * hits, rtol=1e-6, err_msg=f"seed {seed}")
    m = start
    for rate in rng.uniform(0, 0.3, size=20):
        c = constraint.update(c, jnp.float32(rate), ppo)
        m = min(max(m + lr * (rate - budget), 0.0), top)
        assert float(c.multiplier) == pytest.approx(m, rel=1e-5, abs=1e-5), f"seed {seed}"


@pytest.mark.parametrize("field,value", [("collision_budget", 1.5),
                                         ("collision_multiplier_lr", -1.0),
                                         ("collision_multiplier_max", -2.0)])
def test_bad_settings_name_the_field(field, value):
    with pytest.raises(ConfigError, match=f"ppo.{field}"):
        PPOConfig(**{field: value})


def _config(**ppo):
    base = PPOConfig(num_envs=16, unroll_length=16, num_minibatches=2, num_epochs=1,
                     hidden_sizes=(16,), total_timesteps=16 * 16 * 4)
    return TrainConfig(ppo=dataclasses.replace(base, **ppo), iterations_per_chunk=4)


@pytest.mark.slow  # end-to-end size: the slow tier (the fast one stays under 5 minutes)
def test_trainer_charges_collisions_and_steps_the_multiplier():
    """Two trainers from the same key differ only by the multiplier: their rollouts are the
    same (the charge does not change the actions), the mean reward differs by exactly the
    charge on the collisions, and the multiplier follows the iterations' collision rates."""
    rng, seed = fresh_rng()
    env = ToyEnv(max_steps=12, box_m=1.0)
    m0, lr = rng.uniform(1, 5), rng.uniform(1, 10)
    on = make_train(_config(collision_budget=0.0, collision_multiplier_init=m0,
                            collision_multiplier_lr=lr), env)
    off = make_train(_config(), env)
    key = jax.random.PRNGKey(seed)
    s_on, s_off = on.init(key), off.init(key)
    assert s_off.constraint is None
    assert len(jax.tree.leaves(s_on)) == len(jax.tree.leaves(s_off)) + 2  # multiplier, budget
    s_on, met_on = jax.jit(on.iteration)(s_on)
    _, met_off = jax.jit(off.iteration)(s_off)
    steps = 16 * 16
    charged = m0 * float(met_on["episode/count"] * met_on["episode/collision"]) / steps
    assert float(met_on["episode/count"]) == float(met_off["episode/count"])
    assert float(met_on["rollout/reward"]) == pytest.approx(
        float(met_off["rollout/reward"]) - charged, abs=1e-5), f"seed {seed}"
    assert float(s_on.constraint.multiplier) == pytest.approx(
        m0 + lr * float(met_on["episode/collision"]), rel=1e-5), f"seed {seed}"
    # A whole chunk compiles once and keeps the multiplier within its bounds.
    state, metrics = on.train_chunk(s_on)
    assert metrics["constraint/multiplier"].shape == (4,)
    assert 0.0 <= float(state.constraint.multiplier) <= 50.0


def test_needs_a_collision_metric():
    env = ToyEnv()
    trainer = make_train(_config(collision_budget=0.01), env)
    state = trainer.init(jax.random.PRNGKey(0))
    state = state.replace(env_state=state.env_state.replace(metrics={
        k: v for k, v in state.env_state.metrics.items() if k != "episode/collision"}))
    with pytest.raises(ConfigError, match="collision_budget"):
        trainer.iteration(state)
