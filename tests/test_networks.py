"""Actor, critic and Gaussian policy: shapes, initialization, a numpy forward pass, closed forms."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from mjxnav.config import PPOConfig
from mjxnav.networks import (
    Params, gaussian_entropy, gaussian_log_prob, gaussian_sample, make_networks,
)
from helpers.np_reference import np_mlp

OBS, ACT = 423, 2


def randomized(params: Params, rng: np.random.Generator) -> Params:
    """params with every leaf perturbed, so biases and the log-std are not at their init values."""
    return jax.tree.map(lambda x: x + 0.3 * jnp.asarray(rng.standard_normal(x.shape), x.dtype),
                        params)


@pytest.fixture(scope="module")
def nets():
    return make_networks(OBS, ACT, PPOConfig())


@pytest.fixture(scope="module")
def init_params(nets):
    """Initial parameters; their layout is the same for a fixed and a learned std."""
    return jax.jit(nets.init)(jax.random.PRNGKey(0))


def test_shapes_and_initialization(nets, init_params):
    params = init_params
    obs = jax.random.uniform(jax.random.PRNGKey(1), (5, OBS), minval=-1, maxval=1)
    mean, std = nets.policy(params, obs)
    assert mean.shape == (5, ACT) and std.shape == (5, ACT)
    assert nets.value(params, obs).shape == (5,)
    np.testing.assert_allclose(std, math.sqrt(0.6), rtol=1e-6)  # variance 0.6: std ~0.775
    np.testing.assert_allclose(params.log_std, 0.5 * math.log(0.6), rtol=1e-6)
    # Separate 423-64-64-out networks.
    for variables, out in ((params.actor, ACT), (params.critic, 1)):
        layers = variables["params"]["MLP_0"]
        assert [layers[f"Dense_{i}"]["kernel"].shape for i in range(3)] == [
            (OBS, 64), (64, 64), (64, out)]
        hidden = np.asarray(layers["Dense_0"]["kernel"])
        np.testing.assert_allclose(hidden.T @ hidden, 2.0 * np.eye(64), atol=1e-4)  # gain sqrt 2
    # Output gain 0.01: the first policy's mean is close to 0 whatever the observation.
    assert float(jnp.max(jnp.abs(mean))) < 0.1


def test_forward_matches_numpy(nets, init_params):
    rng = np.random.default_rng(7)
    params = randomized(init_params, rng)
    obs = rng.uniform(-1, 1, (6, OBS)).astype(np.float32)
    mean, _ = nets.policy(params, obs)
    np.testing.assert_allclose(mean, np_mlp(params.actor, obs), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(nets.value(params, obs), np_mlp(params.critic, obs)[:, 0],
                               rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("mode", ["fixed", "learned"])
def test_log_prob_and_entropy_closed_forms(mode, init_params):
    nets = make_networks(OBS, ACT, PPOConfig(action_std=mode, action_variance=0.6))
    rng = np.random.default_rng(3)
    params = init_params
    if mode == "learned":
        params = params.replace(log_std=jnp.asarray([-0.7, 0.4], jnp.float32))
    obs = rng.uniform(-1, 1, (4, OBS)).astype(np.float32)
    u = rng.normal(0, 1.5, (4, ACT)).astype(np.float32)
    mean, std = nets.policy(params, obs)
    sigma = np.exp(np.asarray(params.log_std, np.float64))
    for i in range(4):
        ref = stats.multivariate_normal(np.asarray(mean[i], np.float64), np.diag(sigma**2))
        np.testing.assert_allclose(gaussian_log_prob(mean[i], std[i], u[i]), ref.logpdf(u[i]),
                                   rtol=1e-5)
        np.testing.assert_allclose(gaussian_entropy(std[i]), ref.entropy(), rtol=1e-5)


@pytest.mark.parametrize("mode", ["fixed", "learned"])
def test_log_std_gradient_only_when_learned(mode, init_params):
    nets = make_networks(OBS, ACT, PPOConfig(action_std=mode))
    params = init_params
    obs = jax.random.uniform(jax.random.PRNGKey(1), (32, OBS), minval=-1, maxval=1)
    u = jax.random.normal(jax.random.PRNGKey(2), (32, ACT)) * 2.0

    def objective(p):
        mean, std = nets.policy(p, obs)
        return jnp.mean(gaussian_log_prob(mean, std, u)) + jnp.mean(gaussian_entropy(std))

    grads = jax.jit(jax.grad(objective))(params)
    log_std_grad = np.abs(np.asarray(grads.log_std))
    if mode == "learned":
        assert np.all(log_std_grad > 1e-3)
    else:
        assert np.all(log_std_grad == 0.0)
    assert float(jnp.abs(grads.actor["params"]["MLP_0"]["Dense_1"]["kernel"]).sum()) > 0


def test_act_and_sample(nets, init_params):
    params = init_params
    # A large output bias pushes the mean outside [-1, 1]: the action is clipped, u is not.
    layers = params.actor["params"]["MLP_0"]
    biased = params.replace(actor={"params": {"MLP_0": {
        **layers, "Dense_2": {**layers["Dense_2"], "bias": jnp.asarray([3.0, -0.2])}}}})
    obs = jnp.zeros((1000, OBS))
    det = nets.act(biased, obs, deterministic=True)
    np.testing.assert_allclose(det, np.tile([1.0, -0.2], (1000, 1)), atol=1e-5)
    sampled = nets.act(biased, obs, jax.random.PRNGKey(1))
    assert float(jnp.max(jnp.abs(sampled))) <= 1.0
    assert float(jnp.mean(sampled[:, 0] == 1.0)) > 0.9
    mean, std = nets.policy(biased, obs)
    u = gaussian_sample(jax.random.PRNGKey(2), mean, std)
    np.testing.assert_allclose(jnp.std(u, axis=0), math.sqrt(0.6), rtol=0.08)
    np.testing.assert_allclose(jnp.mean(u, axis=0), [3.0, -0.2], atol=0.08)


def test_hidden_sizes_from_config():
    cfg = dataclasses.replace(PPOConfig(), hidden_sizes=(32, 16, 8))
    params = jax.eval_shape(make_networks(10, ACT, cfg).init, jax.random.PRNGKey(0))
    layers = params.critic["params"]["MLP_0"]
    assert [layers[f"Dense_{i}"]["kernel"].shape for i in range(4)] == [
        (10, 32), (32, 16), (16, 8), (8, 1)]
