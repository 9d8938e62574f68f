"""NavEnv as Gymnasium environments: `NavGymEnv` (one environment) and `NavVectorEnv` (a batch).

    import gymnasium
    from mjxnav.deploy.gym import NavGymEnv, NavVectorEnv

    env = NavGymEnv(render_mode="rgb_array")      # a gymnasium.Env
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    envs = NavVectorEnv(num_envs=64)             # a gymnasium.vector.VectorEnv, one jitted batch

Spaces are the true bounds: observation Box(-1, 1, (423,), float32) (`mjxnav.task.env` clips every
component; the layout is in its docstring), action Box(-1, 1, (2,), float32), the velocity
command over `max_speed_cmd_mps` (3 m/s), in the world frame (the heading frame with
`EnvConfig.obs_frame="heading"`: NavEnv turns it). Rewards are NavEnv's; `terminated` is a
collision, `truncated` the time limit (`episode_steps`). When either is set, `info` holds
`is_success` and `episode_metrics` (NavEnv's `episode/*`).

Seeding follows Gymnasium: `reset(seed=s)` seeds the environment's `np_random`, and each reset
draws the JAX key of its layout, start and goal from it, so the same seed gives the same episode
and `reset()` without one continues the stream. `options={"layout": Layout}` resets into a
given layout (`NavEnv.reset_to`).

`NavGymEnv` ends an episode where Gymnasium expects (the observation returned with
terminated/truncated is the ended episode's last one; call `reset` next). `NavVectorEnv` keeps
NavEnv's own auto-reset, which is Gymnasium's same-step mode (`AutoresetMode.SAME_STEP`): on the
step an environment's episode ends it returns the new episode's first observation, and
`info["final_obs"]` (masked by `info["_final_obs"]`) the last one of the episode that ended.
Both draw every auto-reset's layout when it happens (`EnvConfig.layout_draw` "step", whatever
the config holds: a config trained with "rollout" flies here unchanged).

`render_mode="rgb_array"` draws the current episode with `mjxnav.render`: MuJoCo's renderer
(the `top` camera) where a GL context can be made, else its matplotlib top-down view
(`renderer=` picks one). Gymnasium comes with the `gym` extra: `pip install -e ".[gym]"`.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode

from mjxnav.config import EnvConfig
from mjxnav.sim import arena
from mjxnav.sim.layout import Layout
from mjxnav.task.env import EPISODE_METRICS, NavEnv
from mjxnav.viz import render


@functools.lru_cache(maxsize=8)
def _compiled(config: EnvConfig):
    """(NavEnv, jitted reset, reset_to, step, batched reset, batched step) for a config,
    shared by every Gymnasium environment of that config (compiled once each). The NavEnv
    draws its auto-resets' layouts every step (`EnvConfig.layout_draw="step"`) whatever the
    config says: nothing here calls `NavEnv.refresh`, which "rollout" needs."""
    env = NavEnv(dataclasses.replace(config, layout_draw="step"))
    return (env, jax.jit(env.reset), jax.jit(env.reset_to), jax.jit(env.step),
            jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step)))


def _spaces(env: NavEnv) -> tuple[spaces.Box, spaces.Box]:
    return (spaces.Box(-1.0, 1.0, (env.observation_size,), np.float32),
            spaces.Box(-1.0, 1.0, (env.action_size,), np.float32))


def _key(np_random: np.random.Generator) -> jax.Array:
    return jax.random.PRNGKey(int(np_random.integers(0, 2**31 - 1)))


def _action(action, shape: tuple[int, ...]) -> jax.Array:
    """`action` as a float32 array of `shape`; a ValueError naming the expected shape otherwise
    (before JAX sees it)."""
    try:
        a = np.asarray(action, np.float32)
    except (TypeError, ValueError):
        raise ValueError(f"action must be a float array of shape {shape} (got {type(action).__name__})") from None
    if a.shape != shape:
        raise ValueError(f"action must have shape {shape} (got {a.shape})")
    return jnp.asarray(a)


def _layout_option(options, env: NavEnv):
    """The `layout` of reset's options (None without one); a ValueError naming the key or the
    field that is wrong: options must be a dict whose only key is "layout", holding a `Layout`
    with this environment's array shapes."""
    if options is None:
        return None
    if not isinstance(options, dict):
        raise ValueError(f"reset options must be a dict (got {type(options).__name__})")
    unknown = sorted(map(str, set(options) - {"layout"}))
    if unknown:
        raise ValueError(f"reset options take only the key 'layout' (got {', '.join(unknown)})")
    layout = options.get("layout")
    if layout is None:
        return None
    if not isinstance(layout, Layout):
        raise ValueError(f"options['layout'] must be a mjxnav Layout (got {type(layout).__name__})")
    want = jax.eval_shape(lambda k: arena.scenario("6x6", k, env.config.arena), jax.random.PRNGKey(0))
    for field in dataclasses.fields(Layout):
        shape, got = getattr(want, field.name).shape, np.shape(getattr(layout, field.name))
        if got != shape:
            raise ValueError(f"options['layout'].{field.name} must have shape {shape} (got {got})")
    return layout


def _episode_info(metrics: dict) -> dict:
    """What `NavGymEnv.step` reports when an episode ends, from NavEnv's episode/* metrics."""
    figures = {name: float(metrics[f"episode/{name}"]) for name in EPISODE_METRICS}
    return {"is_success": figures["success"] > 0, "episode_metrics": figures}


class NavGymEnv(gymnasium.Env):
    """One NavEnv as a `gymnasium.Env` (see the module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(self, config: EnvConfig | None = None, render_mode: str | None = None,
                 renderer: str = "auto", render_size: int = 320):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array' (got {render_mode!r})")
        if renderer not in ("auto", "mujoco", "matplotlib"):
            raise ValueError(f"renderer must be auto, mujoco or matplotlib (got {renderer!r})")
        self.config = config or EnvConfig()
        self.env, self._reset, self._reset_to, self._step, _, _ = _compiled(self.config)
        self.observation_space, self.action_space = _spaces(self.env)
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.config.control_period_s)}
        self._renderer = renderer
        self._render_size = render_size
        self._state = None
        self._layout = None  # the layout of the current Gymnasium episode
        self._trace: dict[str, list] = {}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        key = _key(self.np_random)
        layout = _layout_option(options, self.env)
        self._state = self._reset(key) if layout is None else self._reset_to(layout, key)
        self._layout = jax.tree_util.tree_map(np.asarray, self._state.info["nav"].layout)
        kin = self.env.vehicle.kinematics(self._state.pipeline_state)
        self._trace = {"position": [np.asarray(kin.position)], "quat": [np.asarray(kin.quat)],
                       "obs": [np.asarray(self._state.obs)]}
        return np.asarray(self._state.obs, np.float32), {}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        self._state = state = self._step(self._state, _action(action, (self.env.action_size,)))
        done = bool(state.done > 0)
        truncated = bool(state.info["truncation"] > 0)
        obs = np.asarray(state.info["final_obs"] if done else state.obs, np.float32)
        info = _episode_info(state.metrics) if done else {}
        if self.render_mode is not None:
            # On the step an episode ends the physics state is already the next episode's.
            quat = (self._trace["quat"][-1] if done
                    else np.asarray(self.env.vehicle.kinematics(state.pipeline_state).quat))
            self._trace["position"].append(np.asarray(state.info["nav"].final_position))
            self._trace["quat"].append(quat)
            self._trace["obs"].append(obs)
        return obs, float(state.reward), done and not truncated, truncated, info

    def render(self):
        if self.render_mode is None:
            return None
        if self._state is None:
            raise RuntimeError("call reset() before render()")

        cfg = self.config
        obs = np.stack(self._trace["obs"])
        position = np.stack(self._trace["position"])
        inside = np.linalg.norm(position[:, :2] - self._layout.goal, axis=-1) < cfg.goal_radius_m
        flight = render.Flight(
            layout=self._layout, position=position, quat=np.stack(self._trace["quat"]),
            ranges=self.env.obs_layout.decode(obs, "lidar"), outcome="flying",
            reached_step=int(np.argmax(inside)) if inside.any() else -1,
            control_period_s=cfg.control_period_s)
        instants = [len(flight.position) - 1]
        if self._renderer == "auto":
            self._renderer = "mujoco" if render.gl_available()[0] else "matplotlib"
        size = self._render_size
        frames = (render.mujoco_frames(flight, cfg, instants, size, size, cameras=("top",))
                  if self._renderer == "mujoco"
                  else render.matplotlib_frames(flight, cfg, instants, size, size))
        return next(iter(frames))

    def close(self):
        self._state = None


class NavVectorEnv(gymnasium.vector.VectorEnv):
    """`num_envs` NavEnvs stepped as one jitted, vmapped batch (see the module docstring)."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, num_envs: int, config: EnvConfig | None = None):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1 (got {num_envs})")
        self.config = config or EnvConfig()
        self.env, _, _, _, self._reset, self._step = _compiled(self.config)
        self.num_envs = num_envs
        self.single_observation_space, self.single_action_space = _spaces(self.env)
        self.observation_space = gymnasium.vector.utils.batch_space(
            self.single_observation_space, num_envs)
        self.action_space = gymnasium.vector.utils.batch_space(self.single_action_space, num_envs)
        self._state = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Every environment starts a new episode; keys come from `np_random` (`seed`)."""
        if options:
            raise ValueError(f"NavVectorEnv.reset takes no options (got keys {sorted(map(str, options))})")
        super().reset(seed=seed)
        keys = jax.random.split(_key(self.np_random), self.num_envs)
        self._state = self._reset(keys)
        return np.asarray(self._state.obs, np.float32), {}

    def step(self, actions):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        actions = _action(actions, (self.num_envs, self.env.action_size))
        self._state = state = self._step(self._state, actions)
        done = np.asarray(state.done) > 0
        truncated = np.asarray(state.info["truncation"]) > 0
        infos: dict[str, Any] = {}
        if done.any():
            metrics = jax.device_get(state.metrics)
            infos = {"final_obs": np.asarray(state.info["final_obs"], np.float32),
                     "_final_obs": done,
                     "is_success": np.asarray(metrics["episode/success"]) > 0, "_is_success": done}
        return (np.asarray(state.obs, np.float32), np.asarray(state.reward, np.float64),
                done & ~truncated, truncated, infos)

    def close_extras(self, **kwargs):
        self._state = None
