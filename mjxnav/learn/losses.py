"""PPO losses: generalized advantage estimation and the clipped surrogate objective.

Pure functions of arrays and parameters; no state, no randomness. Shapes: `T` is the rollout
length (`unroll_length`), `B` the environments of this device, `M` a minibatch of flattened
`T * B` samples, `A` the action size.

When `axis_name` is given (data-parallel training under `shard_map`, or `vmap` in tests), batch
statistics (advantage normalization, explained variance) are taken over the samples of all
devices of that axis, so the result does not depend on how the batch is split.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from mjxnav.config import PPOConfig
from mjxnav.learn.networks import Networks, Params, gaussian_entropy, gaussian_log_prob

ADVANTAGE_EPS = 1e-8
"""Added to the advantages' standard deviation before dividing by it."""


@struct.dataclass
class Batch:
    """On-policy samples for one PPO update; every leaf shares the leading shape [M]."""

    obs: jax.Array
    """(M, obs_size) observations."""
    actions: jax.Array
    """(M, A) raw, unclipped Gaussian samples u."""
    log_probs: jax.Array
    """(M,) log pi_old(u | obs) at sampling time."""
    values: jax.Array
    """(M,) V_old(obs) at sampling time."""
    advantages: jax.Array
    """(M,) GAE advantages."""
    returns: jax.Array
    """(M,) value targets: advantages + values."""
    critic_obs: jax.Array | None = None
    """(M, critic_input_size) what the critic reads, for an asymmetric critic; None: `obs`."""


def compute_gae(
    rewards: jax.Array,
    values: jax.Array,
    next_values: jax.Array,
    terminations: jax.Array,
    dones: jax.Array,
    gamma: float,
    gae_lambda: float,
) -> tuple[jax.Array, jax.Array]:
    """Generalized advantage estimation with truncation kept apart from termination.

    Args:
      rewards: [T, B] reward of step t.
      values: [T, B] V(obs_t).
      next_values: [T, B] V(final_obs_t), the value of the true successor of step t (before any
        auto-reset); used as the bootstrap of step t.
      terminations: [T, B] 1.0 where the episode terminated at step t (no bootstrap: the
        successor has value 0).
      dones: [T, B] 1.0 where the episode ended at step t by termination *or* truncation; cuts
        the lambda-recursion, because step t + 1 belongs to the next episode.
      gamma: discount.
      gae_lambda: GAE lambda; 1.0 gives Monte-Carlo returns, bootstrapped with V(final_obs) on
        truncation and at the end of the rollout.

    Returns:
      (advantages, returns), both [T, B]; returns = advantages + values.

    delta_t = r_t + gamma (1 - term_t) V(final_obs_t) - V(obs_t)
    A_t     = delta_t + gamma lambda (1 - done_t) A_{t+1},   A_T = 0.
    """
    deltas = rewards + gamma * (1.0 - terminations) * next_values - values
    carry_weights = gamma * gae_lambda * (1.0 - dones)

    def backward(advantage_next, step):
        delta, weight = step
        advantage = delta + weight * advantage_next
        return advantage, advantage

    _, advantages = jax.lax.scan(
        backward, jnp.zeros_like(values[0]), (deltas, carry_weights), reverse=True
    )
    return advantages, advantages + values


def _mean(x: jax.Array, axis_name: str | None) -> jax.Array:
    """Mean over every element of x, and over the devices of axis_name when given."""
    m = jnp.mean(x)
    return m if axis_name is None else jax.lax.pmean(m, axis_name)


def normalize(x: jax.Array, axis_name: str | None = None) -> jax.Array:
    """(x - mean) / (std + ADVANTAGE_EPS), population std over all elements (and devices)."""
    mu = _mean(x, axis_name)
    std = jnp.sqrt(_mean(jnp.square(x - mu), axis_name))
    return (x - mu) / (std + ADVANTAGE_EPS)


def explained_variance(values: jax.Array, returns: jax.Array,
                       axis_name: str | None = None) -> jax.Array:
    """1 - Var[returns - values] / Var[returns] over all elements (and devices); 0 if Var is 0.

    1 is a perfect critic, 0 no better than a constant, negative worse. Shapes: any, equal.
    """
    mu_r = _mean(returns, axis_name)
    var_r = _mean(jnp.square(returns - mu_r), axis_name)
    err = returns - values
    mu_e = _mean(err, axis_name)
    var_e = _mean(jnp.square(err - mu_e), axis_name)
    return jnp.where(var_r > 0, 1.0 - var_e / jnp.where(var_r > 0, var_r, 1.0), 0.0)


@struct.dataclass
class LossSettings:
    """The loss's settings as a pytree: the weights may be traced (one per member of a sweep)."""

    clip_epsilon: jax.Array  # () or float
    value_coef: jax.Array  # ()
    entropy_coef: jax.Array  # ()
    normalize_advantages: bool = struct.field(pytree_node=False, default=True)

    @classmethod
    def of(cls, config: PPOConfig, **weights) -> LossSettings:
        """`config`'s settings, with any of the three weights replaced (e.g. by traced values)."""
        values = {k: getattr(config, k) for k in ("clip_epsilon", "value_coef", "entropy_coef")}
        return cls(**{**values, **weights}, normalize_advantages=config.normalize_advantages)


def ppo_loss(
    params: Params,
    networks: Networks,
    batch: Batch,
    config: PPOConfig | LossSettings,
    axis_name: str | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The PPO objective on one minibatch, to minimize.

    loss = policy_loss + value_coef * value_loss - entropy_coef * entropy, with

    - policy_loss = -mean(min(r A, clip(r, 1 - eps, 1 + eps) A)), r = pi(u|s) / pi_old(u|s),
      A normalized over the minibatch (population std) when config.normalize_advantages;
    - value_loss = 0.5 * mean((V(s) - returns)^2), a plain, unclipped squared error: value
      clipping ties the critic's step to the scale of the returns and was found not to help
      (Andrychowicz et al. 2021); the critic is a separate network, so its loss never fights
      the policy's for shared features;
    - entropy = mean entropy of the Gaussian (constant with a fixed std).

    Args:
      params: current parameters.
      networks: the actor-critic that reads them.
      batch: leaves with leading shape [M].
      config: clip_epsilon, value_coef, entropy_coef, normalize_advantages (a PPOConfig, or
        LossSettings when the weights are traced).
      axis_name: when given, advantages are normalized over the minibatches of all devices.

    Returns:
      (loss, metrics): a scalar and a dict of scalars: loss, policy_loss, value_loss, entropy,
      approx_kl (the k3 estimator mean((r - 1) - log r) of KL[pi_old || pi]), clip_fraction
      (share of samples with |r - 1| > eps).
    """
    mean, std = networks.policy(params, batch.obs)
    log_prob = gaussian_log_prob(mean, std, batch.actions)
    log_ratio = log_prob - batch.log_probs
    ratio = jnp.exp(log_ratio)

    advantages = batch.advantages
    if config.normalize_advantages:
        advantages = normalize(advantages, axis_name)
    eps = config.clip_epsilon
    surrogate = jnp.minimum(ratio * advantages, jnp.clip(ratio, 1.0 - eps, 1.0 + eps) * advantages)
    policy_loss = -jnp.mean(surrogate)

    value = networks.value(params, batch.obs if batch.critic_obs is None else batch.critic_obs)
    value_loss = 0.5 * jnp.mean(jnp.square(value - batch.returns))

    entropy = jnp.mean(gaussian_entropy(std))
    loss = policy_loss + config.value_coef * value_loss - config.entropy_coef * entropy

    metrics = {
        "loss": loss,
        "policy_loss": policy_loss,
        "value_loss": value_loss,
        "entropy": entropy,
        "approx_kl": jnp.mean((ratio - 1.0) - log_ratio),
        "clip_fraction": jnp.mean((jnp.abs(ratio - 1.0) > eps).astype(jnp.float32)),
    }
    return loss, jax.lax.stop_gradient(metrics)
