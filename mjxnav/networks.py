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

Initialization (the common PPO choice, Andrychowicz et al. 2021, "What matters in on-policy RL"):
orthogonal hidden kernels with gain sqrt(2) (LeakyReLU's default slope 0.01 makes it almost a
ReLU), zero biases, an actor output kernel with gain 0.01 so that the initial mean is close to 0
and the first policy is close to N(0, std^2 I) whatever the observation, and a critic output
kernel with gain 1.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from mjxnav.config import EnvConfig, PPOConfig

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


class Actor(nn.Module):
    """Observation -> mean of the Gaussian policy."""

    hidden_sizes: Sequence[int]
    action_size: int

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        """(..., obs_size) -> (..., action_size)."""
        return MLP(self.hidden_sizes, self.action_size, output_gain=0.01)(obs)


class Critic(nn.Module):
    """Observation -> state value."""

    hidden_sizes: Sequence[int]

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        """(..., obs_size) -> (...)."""
        return MLP(self.hidden_sizes, 1, output_gain=1.0)(obs)[..., 0]


@struct.dataclass
class Params:
    """Everything the optimizer trains (and, in the fixed-std mode, the constant log-std)."""

    actor: Any
    """Flax variables of `Actor`: {"params": {"MLP_0": {"Dense_<i>": {"kernel": (in, out),
    "bias": (out,)}}}}, i = 0 .. len(hidden_sizes); the last layer has out = action_size."""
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
                  critic_input_size: int | None = None) -> Networks:
    """The actor-critic of `ppo_config` (hidden_sizes, action_std, action_variance); the critic
    reads `critic_input_size` values (default: the observation)."""
    hidden = tuple(ppo_config.hidden_sizes)
    return Networks(
        actor=Actor(hidden, action_size),
        critic=Critic(hidden),
        observation_size=observation_size,
        action_size=action_size,
        critic_input_size=critic_input_size or observation_size,
        learned_std=ppo_config.action_std == "learned",
        init_log_std=0.5 * math.log(ppo_config.action_variance),
    )


@dataclasses.dataclass(frozen=True)
class Policy:
    """A trained policy, the runtime handle: `networks.act(params, obs, key, deterministic)` runs it.

    `mjxnav.checkpoint.load_policy` builds it from a run directory, policy.json or checkpoint;
    evaluate, render, export and sim2sim take it.
    """

    networks: Networks
    params: Any
    env_config: EnvConfig
    ppo_config: PPOConfig
    source: str
    note: str = ""
    """Why this file was picked, when a run directory was given and it is not policy.json."""
