"""Actor and critic networks and the Gaussian policy (Section 3.4, Eq. 1).

The actor and the critic are *separate* MLPs with the same hidden widths
(`PPOConfig.hidden_sizes`, 64-64 by default, docs/sources.md), LeakyReLU between the input and the
hidden layers and between the hidden and the output layer (Section 3.4), and a linear output: the
actor outputs the 2-D mean of the action distribution, the critic one value (the paper's
"actor q = 1, critic q = 2" is a slip, docs/sources.md).

The policy is a diagonal Gaussian over an *unbounded* action `u`; the environment receives
`clip(u, -1, 1)` and log-probabilities are always taken on `u`. Its standard deviation is either

- `action_std="fixed"`: `sqrt(action_variance)` in every component (Eq. 1: covariance 0.6 I, so
  std ~0.775), or
- `action_std="learned"`: a state-independent log-std vector, initialized at
  `log(sqrt(action_variance))` and trained with the rest.

Both modes keep the log-std in `Params.log_std`, so export and evaluation read the std from one
place; in the fixed mode the policy reads it through `stop_gradient`, its gradient is exactly
zero and Adam leaves it unchanged.

The LiDAR encoder (`PPOConfig.lidar_encoder`, not in the paper) is "mlp" by default: the MLP
reads the whole input, as above. With "conv" the ranges (the observation's `lidar` slice,
`mjxnav.task.observation.layout`) first pass through a 1-D convolution stack over the beam axis,
`LidarConv`: one input channel, then per layer `conv_channels[j]` channels of width
`conv_kernels[j]` beams at stride `conv_strides[j]`, VALID padding (the 270-degree fan has two
ends, it is not circular) and LeakyReLU after every layer. Its output, (positions, channels),
is flattened position-major and put in the place of the ranges, so the MLP reads

    [input[:lidar.start], flatten(LidarConv(input[lidar])), input[lidar.stop:]]

The same filters run at every bearing, so an obstacle produces the same features wherever it
lies in the fan, shifted (what NavRL and Aerial Gym use LiDAR and depth convolutions for),
with fewer weights per feature than a dense layer over 417 ranges. The critic's input is the
observation with the privileged features appended (`mjxnav.learn.ppo`), so the convolution reads the
same slice there and the privileged features reach the MLP after `prev_action`. The encoder
belongs to each network: the actor and the critic have their own convolutions. Each layer
is a `BeamConv`, a convolution written as strided slices and one matrix product (its docstring
says why not `nn.Conv`).

With "minpool" the ranges are replaced by the minimum of each sector of `pool_beams` adjacent
beams (`sector_min`; the last sector holds the remainder, 417 beams in sectors of 9 give 47
values), so the MLP reads

    [input[:lidar.start], sector_min(input[lidar]), input[lidar.stop:]]

It has no weights. What it keeps is the nearest return in each direction, the one number
obstacle avoidance needs: a cylinder (0.3 m radius) 3 m away fills some 18 of the 417 beams, a
dip the MLP must otherwise learn to find at every bearing, and is two or three low sectors
here. The same pooling runs in the actor and in the critic.

With "convpool" the MLP reads both, the sector minima first:

    [input[:lidar.start], sector_min(input[lidar]), flatten(LidarConv(input[lidar])),
     input[lidar.stop:]]

the nearest return of every sector, which the min-pool policies learn to search with, beside
the convolution's features of the full-resolution scan (the shape of a cylinder's edge or a
gap's end within a sector, which the minimum drops). The convolution is the same `LidarConv_0`
as "conv"'s, so the parameter tree is "conv"'s with a wider first dense layer.

Initialization (the common PPO choice, Andrychowicz et al. 2021, "What matters in on-policy RL"):
orthogonal hidden and convolution kernels with gain sqrt(2) (LeakyReLU's default slope 0.01
makes it almost a ReLU; a convolution kernel (width, in, out) is orthogonal as a
(width * in, out) matrix, as flax's `nn.Conv` initializes it), zero biases, an actor output
kernel with gain 0.01 so that the initial mean is close to 0 and the first policy is close to
N(0, std^2 I) whatever the observation, and a critic output kernel with gain 1.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from mjxnav.config import ConfigError, EnvConfig, PPOConfig, check_lidar_encoder
from mjxnav.task.observation import ObservationLayout, layout, sector_minima

_LOG_2PI = math.log(2.0 * math.pi)


class MLP(nn.Module):
    """Dense layers with LeakyReLU after every hidden layer and a linear output layer."""

    hidden_sizes: Sequence[int]
    """Widths of the hidden layers."""
    output_size: int
    """Width of the output layer."""
    output_gain: float = 1.0
    """Gain of the orthogonal initialization of the output kernel."""

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        """(..., in) -> (..., output_size)."""
        for width in self.hidden_sizes:
            x = nn.Dense(width, kernel_init=nn.initializers.orthogonal(math.sqrt(2.0)),
                         bias_init=nn.initializers.zeros)(x)
            x = nn.leaky_relu(x)
        return nn.Dense(self.output_size, kernel_init=nn.initializers.orthogonal(self.output_gain),
                        bias_init=nn.initializers.zeros)(x)


@dataclasses.dataclass(frozen=True)
class ConvEncoder:
    """Where the ranges lie in a network's input and the conv stack that reads them (static)."""

    lidar: tuple[int, int]
    """[start, stop) of the LiDAR ranges in the input."""
    channels: tuple[int, ...]
    """Output channels of each layer."""
    kernels: tuple[int, ...]
    """Kernel width of each layer, beams."""
    strides: tuple[int, ...]
    """Stride of each layer, beams."""


class BeamConv(nn.Module):
    """One VALID 1-D convolution (cross-correlation) over the beam axis, as a windowed matrix
    product: `nn.Conv`'s arithmetic, parameters and initialization, but not its lowering.
    XLA:CPU runs a convolution inside a loop body (the trainer's `lax.scan`s) some 25 times
    slower than outside one (jax-ml/jax#12868), its gradient included; the `width` strided
    slices and one dot product here run at matrix-product speed on every backend."""

    features: int
    width: int
    """Kernel width, beams."""
    stride: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        """(..., length, in) -> (..., (length - width) // stride + 1, features)."""
        kernel = self.param("kernel", nn.initializers.orthogonal(math.sqrt(2.0)),
                            (self.width, x.shape[-1], self.features))  # (width, in, out)
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        positions = (x.shape[-2] - self.width) // self.stride + 1
        span = self.stride * (positions - 1) + 1
        # windows[..., p, k, c] = x[..., p * stride + k, c]
        windows = jnp.stack([x[..., k:k + span:self.stride, :] for k in range(self.width)], axis=-2)
        return jnp.einsum("...pkc,kco->...po", windows, kernel) + bias


class LidarConv(nn.Module):
    """Ranges -> flattened features of a VALID-padded 1-D conv stack, LeakyReLU after each layer."""

    channels: Sequence[int]
    kernels: Sequence[int]
    strides: Sequence[int]

    @nn.compact
    def __call__(self, ranges: jax.Array) -> jax.Array:
        """(..., num_beams) -> (..., positions * channels[-1]), position-major."""
        x = ranges[..., None]  # (..., num_beams, 1): beams are the spatial axis, one channel
        for j, (features, width, stride) in enumerate(zip(self.channels, self.kernels, self.strides)):
            x = nn.leaky_relu(BeamConv(features, width, stride, name=f"Conv_{j}")(x))
        return x.reshape(*x.shape[:-2], x.shape[-2] * x.shape[-1])


@dataclasses.dataclass(frozen=True)
class PoolEncoder:
    """Where the ranges lie in a network's input and the sector width of their min-pool (static)."""

    lidar: tuple[int, int]
    """[start, stop) of the LiDAR ranges in the input."""
    beams: int
    """Beams per sector (`PPOConfig.pool_beams`)."""


@dataclasses.dataclass(frozen=True)
class ConvPoolEncoder:
    """Both encoders on the same ranges: their sector minima, then the conv features (static)."""

    lidar: tuple[int, int]
    """[start, stop) of the LiDAR ranges in the input."""
    channels: tuple[int, ...]
    kernels: tuple[int, ...]
    strides: tuple[int, ...]
    beams: int
    """Beams per sector of the min-pool (`PPOConfig.pool_beams`)."""


Encoder = ConvEncoder | PoolEncoder | ConvPoolEncoder | None


def sector_min(ranges: jax.Array, beams: int) -> jax.Array:
    """(..., num_beams) -> (..., ceil(num_beams / beams)): the minimum of each run of `beams`
    adjacent ranges, the last run holding the remainder (padded with its own last range)."""
    return sector_minima(ranges, beams, jnp)


def _encode(encoder: Encoder, x: jax.Array) -> jax.Array:
    """The MLP's input: `x` itself, or with the ranges replaced by their conv features, their
    sector minima or both (module docstring). Call inside a compact module (a conv encoder
    creates that module's `LidarConv_0`)."""
    if encoder is None:
        return x
    start, stop = encoder.lidar
    ranges = x[..., start:stop]
    features = []
    if isinstance(encoder, (PoolEncoder, ConvPoolEncoder)):
        features.append(sector_min(ranges, encoder.beams))
    if isinstance(encoder, (ConvEncoder, ConvPoolEncoder)):
        features.append(LidarConv(encoder.channels, encoder.kernels, encoder.strides)(ranges))
    return jnp.concatenate([x[..., :start], *features, x[..., stop:]], axis=-1)


class Actor(nn.Module):
    """Observation -> mean of the Gaussian policy."""

    hidden_sizes: Sequence[int]
    action_size: int
    encoder: Encoder = None
    """The LiDAR convolution (lidar_encoder="conv"), min-pool ("minpool") or both ("convpool"),
    or None: the MLP reads the observation."""

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        """(..., obs_size) -> (..., action_size)."""
        return MLP(self.hidden_sizes, self.action_size, output_gain=0.01)(_encode(self.encoder, obs))


class Critic(nn.Module):
    """Observation (and privileged features) -> state value."""

    hidden_sizes: Sequence[int]
    encoder: Encoder = None
    """As `Actor.encoder` (its own weights); the privileged features lie after `lidar`."""

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        """(..., critic_input_size) -> (...)."""
        return MLP(self.hidden_sizes, 1, output_gain=1.0)(_encode(self.encoder, obs))[..., 0]


@struct.dataclass
class Params:
    """Everything the optimizer trains (and, in the fixed-std mode, the constant log-std)."""

    actor: Any
    """Flax variables of `Actor`: {"params": {"MLP_0": {"Dense_<i>": {"kernel": (in, out),
    "bias": (out,)}}}}, i = 0 .. len(hidden_sizes); the last layer has out = action_size. With
    the conv or convpool encoder also "LidarConv_0": {"Conv_<j>": {"kernel": (width, in, out),
    "bias": (out,)}}, j = 0 .. len(conv_channels) - 1, in = 1 for j = 0."""
    critic: Any
    """Flax variables of `Critic`, laid out as `actor` with a last layer of width 1."""
    log_std: jax.Array
    """(action_size,) log standard deviation of the policy; constant unless action_std="learned"."""


def gaussian_log_prob(mean: jax.Array, std: jax.Array, u: jax.Array) -> jax.Array:
    """log N(u; mean, diag(std^2)): (..., A) x3 -> (...)."""
    z = (u - mean) / std
    return jnp.sum(-0.5 * z * z - jnp.log(std) - 0.5 * _LOG_2PI, axis=-1)


def gaussian_entropy(std: jax.Array) -> jax.Array:
    """Entropy of N(., diag(std^2)) in nats: (..., A) -> (...)."""
    return jnp.sum(0.5 + 0.5 * _LOG_2PI + jnp.log(std), axis=-1)


def gaussian_sample(key: jax.Array, mean: jax.Array, std: jax.Array) -> jax.Array:
    """An unbounded sample u ~ N(mean, diag(std^2)), shaped like mean (..., A)."""
    return mean + std * jax.random.normal(key, mean.shape, mean.dtype)


@dataclasses.dataclass(frozen=True)
class Networks:
    """The actor, the critic and the Gaussian policy built on them; pure functions of `Params`.

    Build it with `make_networks`. Observations may carry any leading batch shape.
    """

    actor: Actor
    critic: Critic
    observation_size: int
    action_size: int
    critic_input_size: int
    """What the critic reads: observation_size, or more with an asymmetric (privileged) critic."""
    learned_std: bool
    """True for action_std="learned": the log-std receives gradients."""
    init_log_std: float
    """log(sqrt(action_variance)): the fixed log-std, or the initial one when learned."""

    def init(self, key: jax.Array) -> Params:
        """Fresh parameters: actor and critic from independent halves of `key`."""
        actor_key, critic_key = jax.random.split(key)
        dummy = jnp.zeros((1, self.observation_size), jnp.float32)
        return Params(
            actor=self.actor.init(actor_key, dummy),
            critic=self.critic.init(critic_key, jnp.zeros((1, self.critic_input_size), jnp.float32)),
            log_std=jnp.full((self.action_size,), self.init_log_std, jnp.float32),
        )

    def std(self, params: Params) -> jax.Array:
        """(action_size,) standard deviation; gradients reach it only when learned."""
        log_std = params.log_std if self.learned_std else jax.lax.stop_gradient(params.log_std)
        return jnp.exp(log_std)

    def policy(self, params: Params, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(mean, std), both (..., action_size), of the action distribution at obs (..., obs_size)."""
        mean = self.actor.apply(params.actor, obs)
        return mean, jnp.broadcast_to(self.std(params), mean.shape)

    def value(self, params: Params, obs: jax.Array) -> jax.Array:
        """State value (...) for the critic's input (..., critic_input_size): the observation,
        with the privileged features appended for an asymmetric critic."""
        return self.critic.apply(params.critic, obs)

    def act(self, params: Params, obs: jax.Array, key: jax.Array | None = None,
            deterministic: bool = False) -> jax.Array:
        """The action sent to the environment, clip(u, -1, 1), shaped (..., action_size).

        `deterministic` (a Python bool) returns the clipped mean and ignores `key`; otherwise u is
        sampled from the policy with `key`.
        """
        mean, std = self.policy(params, obs)
        u = mean if deterministic else gaussian_sample(key, mean, std)
        return jnp.clip(u, -1.0, 1.0)


def make_networks(observation_size: int, action_size: int, ppo_config: PPOConfig,
                  critic_input_size: int | None = None,
                  obs_layout: ObservationLayout | None = None) -> Networks:
    """The actor-critic of `ppo_config` (hidden_sizes, action_std, action_variance, the LiDAR
    encoder); the critic reads `critic_input_size` values (default: the observation).

    `obs_layout` (`mjxnav.task.observation.layout(env_config)`) says where the ranges lie; every
    encoder but "mlp" needs it (an observation without a LiDAR field has no ranges to encode)
    and checks its conv stack and sectors against the beam count. Raises ConfigError with a one-line message."""
    hidden = tuple(ppo_config.hidden_sizes)
    encoder = None
    if ppo_config.lidar_encoder != "mlp":
        if obs_layout is None or "lidar" not in obs_layout.names:
            raise ConfigError(f'ppo.lidar_encoder="{ppo_config.lidar_encoder}" needs an '
                              "observation with a LiDAR field (the env's observation layout); "
                              "this one has none")
        if obs_layout.size != observation_size:
            raise ConfigError(f"the observation layout has {obs_layout.size} values but the "
                              f"observation {observation_size}")
        lidar = obs_layout.slice("lidar")
        check_lidar_encoder(ppo_config, lidar.stop - lidar.start)
        where = (lidar.start, lidar.stop)
        stack = (tuple(ppo_config.conv_channels), tuple(ppo_config.conv_kernels),
                 tuple(ppo_config.conv_strides))
        if ppo_config.lidar_encoder == "minpool":
            encoder = PoolEncoder(where, int(ppo_config.pool_beams))
        elif ppo_config.lidar_encoder == "convpool":
            encoder = ConvPoolEncoder(where, *stack, int(ppo_config.pool_beams))
        else:
            encoder = ConvEncoder(where, *stack)
    return Networks(
        actor=Actor(hidden, action_size, encoder),
        critic=Critic(hidden, encoder),
        observation_size=observation_size,
        action_size=action_size,
        critic_input_size=critic_input_size or observation_size,
        learned_std=ppo_config.action_std == "learned",
        init_log_std=0.5 * math.log(ppo_config.action_variance),
    )


@dataclasses.dataclass(frozen=True)
class Policy:
    """A trained policy, the runtime handle: `networks.act(params, obs, key, deterministic)` runs it.

    `mjxnav.learn.checkpoint.load_policy` builds it from a run directory, policy.json or checkpoint;
    evaluate, render, export and sim2sim take it.
    """

    networks: Networks
    params: Any
    env_config: EnvConfig
    ppo_config: PPOConfig
    source: str
    note: str = ""
    """Why this file was picked, when a run directory was given and it is not policy.json."""


def critic_input_size(env: EnvConfig, ppo: PPOConfig) -> int:
    """What the critic reads: the observation, plus the privileged features if enabled."""
    return layout(env).size + (env.privileged_size if ppo.privileged_critic else 0)
