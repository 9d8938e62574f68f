"""Actor, critic and Gaussian policy: shapes, initialization, a numpy forward pass, closed forms;
the conv, min-pool and convpool LiDAR encoders against loop references, and the "mlp" encoder
unchanged."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

import flax.linen as nn

from mjxnav.task import observation
from mjxnav.config import ConfigError, EnvConfig, LidarConfig, PPOConfig
from mjxnav.learn.networks import MLP, Params, gaussian_entropy, gaussian_log_prob, gaussian_sample, make_networks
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


# ------------------------------------------------------------------------- the LiDAR encoder

PRIVILEGED = 7


def random_encoder_networks(layout, cfg: PPOConfig, seed: int):
    """Networks of `cfg` on `layout` with a privileged critic, randomized parameters, and 6
    random observations with the critic's input (privileged features appended)."""
    nets = make_networks(layout.size, ACT, cfg, layout.size + PRIVILEGED, layout)
    rng = np.random.default_rng(seed)
    params = randomized(nets.init(jax.random.PRNGKey(seed)), rng)
    obs = rng.uniform(-1, 1, (6, layout.size)).astype(np.float32)
    critic_in = np.concatenate([obs, rng.uniform(-1, 1, (6, PRIVILEGED)).astype(np.float32)], 1)
    return nets, params, obs, critic_in


def loop_conv_network(variables, x, lidar: slice, strides):
    """Independent reference of a conv network (float64): every output position of every conv
    layer computed by its own window sum, LeakyReLU(0.01), the last layer's (position, channel)
    features flattened position-major in the place of the ranges, then the MLP."""
    x = np.asarray(x, np.float64)
    features = loop_conv_features(variables, x[:, lidar], strides)
    return np_mlp(variables, np.concatenate([x[:, :lidar.start], features, x[:, lidar.stop:]], 1))


def loop_conv_features(variables, ranges, strides):
    """(B, beams) -> (B, positions * channels): `loop_conv_network`'s features, float64."""
    convs = variables["params"]["LidarConv_0"]
    y = np.asarray(ranges, np.float64)[:, :, None]  # (B, beams, 1)
    for j, stride in enumerate(strides):
        kernel = np.asarray(convs[f"Conv_{j}"]["kernel"], np.float64)  # (width, in, out)
        bias = np.asarray(convs[f"Conv_{j}"]["bias"], np.float64)
        width = kernel.shape[0]
        positions = (y.shape[1] - width) // stride + 1
        out = np.empty((y.shape[0], positions, kernel.shape[2]))
        for p in range(positions):
            window = y[:, p * stride:p * stride + width, :]  # (B, width, in)
            out[:, p, :] = bias + sum(window[:, k, :] @ kernel[k] for k in range(width))
        y = np.where(out > 0, out, 0.01 * out)
    return np.stack([y[:, p, c] for p in range(y.shape[1]) for c in range(y.shape[2])], axis=1)


@pytest.mark.slow
@pytest.mark.parametrize("beams, channels, kernels, strides", [
    (417, (16, 32), (8, 4), (4, 2)),  # the defaults
    (53, (3, 4, 5), (5, 3, 2), (2, 1, 3)),
])
def test_conv_networks_match_a_loop_reference(beams, channels, kernels, strides, fresh_seed):
    """The conv actor's mean and the privileged critic's value, on random weights and inputs."""
    layout = observation.layout(EnvConfig(lidar=LidarConfig(num_beams=beams)))
    cfg = PPOConfig(lidar_encoder="conv", conv_channels=channels, conv_kernels=kernels,
                    conv_strides=strides, hidden_sizes=(24, 16))
    nets, params, obs, critic_in = random_encoder_networks(layout, cfg, fresh_seed)
    lidar = layout.slice("lidar")
    mean, _ = nets.policy(params, obs)
    np.testing.assert_allclose(mean, loop_conv_network(params.actor, obs, lidar, strides),
                               rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(nets.value(params, critic_in),
                               loop_conv_network(params.critic, critic_in, lidar, strides)[:, 0],
                               rtol=1e-4, atol=1e-4)
    # The ranges alone go through the convolution: the MLP reads the other 6 values (and the
    # critic the 7 privileged ones) beside the features.
    positions = beams
    for k, s in zip(kernels, strides):
        positions = (positions - k) // s + 1
    assert params.actor["params"]["MLP_0"]["Dense_0"]["kernel"].shape[0] == positions * channels[-1] + 6
    assert params.critic["params"]["MLP_0"]["Dense_0"]["kernel"].shape[0] == (
        positions * channels[-1] + 6 + PRIVILEGED)


def test_conv_initialization():
    """Orthogonal conv kernels of gain sqrt(2) over (width * in, out), zero biases, a mean
    close to 0 at first."""
    layout = observation.layout(EnvConfig())
    nets = make_networks(layout.size, ACT, PPOConfig(lidar_encoder="conv"), obs_layout=layout)
    params = nets.init(jax.random.PRNGKey(0))
    for variables in (params.actor, params.critic):
        convs = variables["params"]["LidarConv_0"]
        assert [convs[f"Conv_{j}"]["kernel"].shape for j in range(2)] == [(8, 1, 16), (4, 16, 32)]
        for j in range(2):
            k = np.asarray(convs[f"Conv_{j}"]["kernel"]).reshape(-1, convs[f"Conv_{j}"]["kernel"].shape[2])
            gram = k @ k.T if k.shape[0] < k.shape[1] else k.T @ k
            np.testing.assert_allclose(gram, 2.0 * np.eye(len(gram)), atol=1e-4)
            assert not np.any(np.asarray(convs[f"Conv_{j}"]["bias"]))
    obs = jax.random.uniform(jax.random.PRNGKey(1), (5, layout.size), minval=-1, maxval=1)
    assert float(jnp.max(jnp.abs(nets.policy(params, obs)[0]))) < 0.1


def test_mlp_encoder_is_the_network_of_before(fresh_seed):
    """lidar_encoder="mlp" (whatever the conv settings, with or without a layout) has the same
    parameter tree and values, and gives the same actions, as the plain MLPs it always built."""

    class BeforeActor(nn.Module):  # the actor as it was: one MLP over the observation
        @nn.compact
        def __call__(self, obs):
            return MLP((64, 64), ACT, output_gain=0.01)(obs)

    layout = observation.layout(EnvConfig())
    key = jax.random.PRNGKey(fresh_seed)
    obs = jax.random.uniform(jax.random.fold_in(key, 1), (7, OBS), minval=-1, maxval=1)
    before = BeforeActor().init(jax.random.split(key)[0], jnp.zeros((1, OBS)))
    for cfg, obs_layout in ((PPOConfig(), None), (PPOConfig(), layout),
                            (PPOConfig(conv_channels=(3,), conv_kernels=(500,), conv_strides=(1,)),
                             layout)):
        nets = make_networks(OBS, ACT, cfg, obs_layout=obs_layout)
        params = nets.init(key)
        assert nets.actor.encoder is None and nets.critic.encoder is None
        assert jax.tree_util.tree_structure(params.actor) == jax.tree_util.tree_structure(before)
        for a, b in zip(jax.tree.leaves(params.actor), jax.tree.leaves(before)):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(nets.policy(params, obs)[0], BeforeActor().apply(before, obs))
        assert set(params.critic["params"]) == {"MLP_0"}


@pytest.mark.parametrize("encoder", ["conv", "convpool"])
def test_conv_encoder_needs_a_lidar_that_fits_the_stack(encoder):
    cfg = PPOConfig(lidar_encoder=encoder)
    with pytest.raises(ConfigError, match=f'ppo.lidar_encoder="{encoder}" needs an observation with a LiDAR'):
        make_networks(6, ACT, cfg)
    layout = observation.layout(EnvConfig(lidar=LidarConfig(num_beams=10)))
    with pytest.raises(ConfigError, match="ppo.conv_kernels must be a stack .* on the 10 LiDAR beams"):
        make_networks(layout.size, ACT, cfg, obs_layout=layout)  # 10 beams -> 1 -> none
    with pytest.raises(ConfigError, match="layout has 16 values but the observation 17"):
        make_networks(17, ACT, cfg, obs_layout=layout)
    fits = observation.layout(EnvConfig(lidar=LidarConfig(num_beams=20)))  # 20 -> 4 -> 1
    make_networks(fits.size, ACT, cfg, obs_layout=fits)


# ------------------------------------------------------------------------- the min-pool encoder

def loop_pool_network(variables, x, lidar: slice, pool_beams: int):
    """Independent reference of a min-pool network (float64): each sector's minimum by its own
    slice (the last one shorter), in the place of the ranges, then the MLP."""
    x = np.asarray(x, np.float64)
    pooled = loop_pool_features(x[:, lidar], pool_beams)
    return np_mlp(variables, np.concatenate([x[:, :lidar.start], pooled, x[:, lidar.stop:]], 1))


def loop_pool_features(ranges, pool_beams: int):
    """(B, beams) -> (B, sectors): each sector's minimum by its own slice (the last shorter)."""
    return np.stack([ranges[:, s:s + pool_beams].min(axis=1)
                     for s in range(0, ranges.shape[1], pool_beams)], axis=1)


@pytest.mark.slow
@pytest.mark.parametrize("beams, pool_beams, sectors", [
    (417, 9, 47),  # the default: 46 sectors of 9 and one of 3
    (53, 5, 11),
    (40, 8, 5),  # whole sectors, no padding
    (12, 1, 12),  # one beam per sector: the ranges themselves
    (12, 12, 1),
])
def test_pool_networks_match_a_loop_reference(beams, pool_beams, sectors, fresh_seed):
    """The min-pool actor's mean and the privileged critic's value, on random weights and
    inputs; the MLPs read the sector minima, the other 6 values (and 7 privileged ones)."""
    layout = observation.layout(EnvConfig(lidar=LidarConfig(num_beams=beams)))
    cfg = PPOConfig(lidar_encoder="minpool", pool_beams=pool_beams, hidden_sizes=(24, 16))
    nets, params, obs, critic_in = random_encoder_networks(layout, cfg, fresh_seed)
    lidar = layout.slice("lidar")
    np.testing.assert_allclose(nets.policy(params, obs)[0],
                               loop_pool_network(params.actor, obs, lidar, pool_beams),
                               rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(nets.value(params, critic_in),
                               loop_pool_network(params.critic, critic_in, lidar, pool_beams)[:, 0],
                               rtol=1e-4, atol=1e-4)
    assert set(params.actor["params"]) == {"MLP_0"}  # no weights of its own
    assert params.actor["params"]["MLP_0"]["Dense_0"]["kernel"].shape[0] == sectors + 6
    assert params.critic["params"]["MLP_0"]["Dense_0"]["kernel"].shape[0] == sectors + 6 + PRIVILEGED


def test_pool_keeps_the_nearest_return_of_each_sector(fresh_seed):
    """A scan with nothing in range but one narrow obstacle: exactly the sectors its beams fall
    in read it, the others read +1 (nothing in range)."""
    from mjxnav.learn.networks import sector_min

    rng = np.random.default_rng(fresh_seed)
    ranges = np.ones((417,), np.float32)
    first = int(rng.integers(0, 417 - 18))
    ranges[first:first + 18] = rng.uniform(-1, 0, 18)  # a cylinder 3 m away: about 18 beams
    pooled = np.asarray(sector_min(jnp.asarray(ranges), 9))
    hit = np.flatnonzero(pooled < 1)
    np.testing.assert_array_equal(hit, np.arange(first // 9, (first + 17) // 9 + 1))
    assert pooled.min() == ranges.min()


def test_pool_encoder_needs_a_lidar_and_sectors_that_fit():
    cfg = PPOConfig(lidar_encoder="minpool")
    with pytest.raises(ConfigError, match='ppo.lidar_encoder="minpool" needs an observation with a LiDAR'):
        make_networks(6, ACT, cfg)
    layout = observation.layout(EnvConfig(lidar=LidarConfig(num_beams=8)))
    with pytest.raises(ConfigError, match=r"ppo.pool_beams must be in \[1, 8\]"):
        make_networks(layout.size, ACT, cfg, obs_layout=layout)  # 9 beams a sector > 8 beams


# ------------------------------------------------------------------------- both: "convpool"

@pytest.mark.slow
@pytest.mark.parametrize("beams, pool_beams, channels, kernels, strides", [
    (417, 9, (16, 32), (8, 4), (4, 2)),  # the defaults of both
    (53, 5, (3, 4), (5, 3), (2, 1)),
])
def test_convpool_networks_match_a_loop_reference(beams, pool_beams, channels, kernels, strides,
                                                  fresh_seed):
    """lidar_encoder="convpool": the MLPs read the other values, then the sector minima, then
    the conv features of the same ranges, against the two loop references; its parameter tree is
    the conv encoder's."""
    layout = observation.layout(EnvConfig(lidar=LidarConfig(num_beams=beams)))
    cfg = PPOConfig(lidar_encoder="convpool", pool_beams=pool_beams, conv_channels=channels,
                    conv_kernels=kernels, conv_strides=strides, hidden_sizes=(24, 16))
    nets, params, obs, critic_in = random_encoder_networks(layout, cfg, fresh_seed)
    lidar = layout.slice("lidar")

    def reference(variables, x):
        x = np.asarray(x, np.float64)
        ranges = x[:, lidar]
        return np_mlp(variables, np.concatenate(
            [x[:, :lidar.start], loop_pool_features(ranges, pool_beams),
             loop_conv_features(variables, ranges, strides), x[:, lidar.stop:]], 1))

    np.testing.assert_allclose(nets.policy(params, obs)[0], reference(params.actor, obs),
                               rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(nets.value(params, critic_in), reference(params.critic, critic_in)[:, 0],
                               rtol=1e-4, atol=1e-4)
    conv_only = make_networks(layout.size, ACT, dataclasses.replace(cfg, lidar_encoder="conv"),
                              obs_layout=layout).init(jax.random.PRNGKey(fresh_seed))
    assert set(params.actor["params"]) == {"LidarConv_0", "MLP_0"}
    sectors = -(-beams // pool_beams)
    assert params.actor["params"]["MLP_0"]["Dense_0"]["kernel"].shape[0] == (
        conv_only.actor["params"]["MLP_0"]["Dense_0"]["kernel"].shape[0] + sectors)
    assert params.critic["params"]["MLP_0"]["Dense_0"]["kernel"].shape[0] == (
        params.actor["params"]["MLP_0"]["Dense_0"]["kernel"].shape[0] + PRIVILEGED)


def test_convpool_encoder_checks_its_sectors_too():
    """Sectors wider than the scan fail with the field's name, though the conv stack fits (the
    stack's own checks: `test_conv_encoder_needs_a_lidar_that_fits_the_stack`)."""
    cfg = PPOConfig(lidar_encoder="convpool")
    narrow = observation.layout(EnvConfig(lidar=LidarConfig(num_beams=20)))  # the stack fits
    with pytest.raises(ConfigError, match=r"ppo.pool_beams must be in \[1, 20\]"):
        make_networks(narrow.size, ACT, dataclasses.replace(cfg, pool_beams=21), obs_layout=narrow)
    make_networks(narrow.size, ACT, cfg, obs_layout=narrow)
