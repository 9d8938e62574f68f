"""NavEnv under brax's own trainer: `wrap`, the `wrap_env_fn` that brax's `ppo.train` needs.

    from brax.training.agents.ppo import train as ppo
    import mjxnav

    env = mjxnav.NavEnv()
    make_policy, params, metrics = ppo.train(
        environment=env, wrap_env_fn=mjxnav.brax_training_wrap,
        num_timesteps=40_000, episode_length=env.config.episode_steps, num_envs=64, ...)

NavEnv resets itself on the step an episode ends, drawing a fresh layout, start and goal.
brax's default wrapping (`brax.envs.training.wrap`: VmapWrapper, EpisodeWrapper,
AutoResetWrapper) would undo that: AutoResetWrapper puts back the first observation and physics
state of each environment on every done, so every episode would replay the first layout (with
the new layout's info beside the old physics), and EpisodeWrapper would count NavEnv's time
limit as a termination (its truncation is `1 - done`, and NavEnv is done then). So NavEnv
refuses to be stepped under AutoResetWrapper, with a one-line error that names this function.

`wrap(env)` is brax's VmapWrapper plus `BraxTrainingInfo`, which gives brax's PPO and its
evaluator (`run_evals=True`) the keys they read, from NavEnv's own episode bookkeeping, and
resets, truncates and replaces nothing:
- `info["episode_done"]`, `info["episode_metrics"]` (`sum_reward`, `length` and the other
  `mjxnav.task.env.EPISODE_METRICS`, valid where episode_done) for the training rollout;
- `info["steps"]`, the steps of the current episode (on the step it ends: its length), which
  brax's EvalWrapper records as the episode length; `info["truncation"]` is NavEnv's own;
- `metrics["episode/*"]` held at zero except on the step an episode ends, so the sums that
  brax's evaluator takes over each first episode are that episode's figures
  (`eval/episode_episode/success` is the success rate, `eval/episode_reward` the return).
"""

from __future__ import annotations

import jax.numpy as jnp
from brax.envs.base import Wrapper
from brax.envs.wrappers.training import VmapWrapper

from mjxnav.task.env import EPISODE_METRICS


class BraxTrainingInfo(Wrapper):
    """brax's episode keys from a batched, self-resetting NavEnv (see the module docstring)."""

    KEYS = ("episode_done", "episode_metrics", "steps")

    @staticmethod
    def _with_info(state):
        m = state.metrics
        done = state.done
        info = dict(state.info)
        info["episode_done"] = done
        info["episode_metrics"] = {
            "sum_reward": m["episode/return"], "length": m["episode/length"],
            **{name: m[f"episode/{name}"] for name in EPISODE_METRICS
               if name not in ("return", "length")}}
        info["steps"] = jnp.where(done > 0, m["episode/length"],
                                  state.info["nav"].step.astype(jnp.float32))
        metrics = {k: v * done if k.startswith("episode/") else v for k, v in m.items()}
        return state.replace(info=info, metrics=metrics)

    def reset(self, rng):
        return self._with_info(self.env.reset(rng))

    def step(self, state, action):
        return self._with_info(self.env.step(state, action))


def wrap(env, episode_length: int | None = None, action_repeat: int = 1, randomization_fn=None):
    """brax's `wrap_env_fn` for NavEnv: `BraxTrainingInfo(VmapWrapper(env))`.

    `episode_length` must be None or the env's own `config.episode_steps` (brax's evaluator
    unrolls that many steps); action repeat and brax's domain randomization are refused, since
    NavEnv draws its own layout per episode; so is `EnvConfig.layout_draw="rollout"`, whose
    `NavEnv.refresh` brax never calls. Raises ValueError with a one-line message."""
    steps = env.config.episode_steps
    if episode_length is not None and episode_length != steps:
        raise ValueError(f"episode_length={episode_length}: NavEnv ends its episodes after "
                         f"config.episode_steps={steps} steps; pass episode_length={steps}")
    if action_repeat != 1:
        raise ValueError(f"action_repeat={action_repeat}: NavEnv's control period is its own "
                         "(EnvConfig.control_period_s); pass action_repeat=1")
    if env.draw.refreshes:
        raise ValueError("env.layout_draw='rollout' needs NavEnv.refresh once per rollout, which "
                         "brax's trainer never calls; build the NavEnv with layout_draw='step'")
    if randomization_fn is not None:
        raise ValueError("randomization_fn: NavEnv draws a fresh layout every episode itself; "
                         "pass randomization_fn=None")
    return BraxTrainingInfo(VmapWrapper(env))
