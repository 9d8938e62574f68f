"""Sim-to-sim: the exported policy flown by C MuJoCo with no JAX in the loop (`fly`), beside the
MJX evaluation on the same held-out layouts (`compare`), and the policy's latency per action on
one CPU core (`latency_on_one_core`).

The scene, sensor, controller and comparison are described in `mjxnav.cli.sim2sim`, the
command line `python -m mjxnav.sim2sim`.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import jax
import mujoco
import numpy as np

from mjxnav import scenarios as registry
from mjxnav.config import ArenaConfig, EnvConfig
from mjxnav.deploy import control_numpy
from mjxnav.deploy.export import NumpyPolicy, onnx_session
from mjxnav.evaluation.stats import wilson_interval
from mjxnav.io_safe import load_json
from mjxnav.evaluation.trials import run_trials, scenario_layouts
from mjxnav.learn.checkpoint import POLICY_JSON
from mjxnav.learn.networks import Policy
from mjxnav.sim import arena, control, motion, safety
from mjxnav.sim.vehicle import VehicleParams
from mjxnav.task import observation
from mjxnav.task.env import NavEnv

DEFAULT_SCENARIOS = ("6x6", "9x9", "12x12", "random", "env1", "env2", "env3", "env4")
TABLE3_JITTER_M = 0.2


def _order(name: str) -> int:
    names = registry.names()
    return names.index(name) if name in names else len(names)
"""Start jitter (+- m) that makes the fixed Table 3 layouts distinct trials."""


# ---------------------------------------------------------------------------------- scene


@dataclasses.dataclass(frozen=True)
class SceneObstacles:
    """The walls and cylinders of a compiled scene, read from its geoms (group
    `arena.OBSTACLE_GROUP`, static), for the collision check. Boxes: center (Nb, 3) m,
    rotation (Nb, 3, 3), half-sizes (Nb, 3) m; cylinders: center (Nc, 3) m, radius (Nc,) m,
    half-height (Nc,) m."""

    box_center: np.ndarray
    box_rotation: np.ndarray
    box_half: np.ndarray
    cyl_center: np.ndarray
    cyl_radius: np.ndarray
    cyl_half_height: np.ndarray

    @classmethod
    def of(cls, model, data) -> SceneObstacles:

        # Static geoms and those of mocap bodies (moving cylinders, at their current place).
        body = model.geom_bodyid
        fixed = (model.body_weldid[body] == 0) | (model.body_mocapid[body] >= 0)
        group = fixed & (model.geom_group == arena.OBSTACLE_GROUP)
        box = group & (model.geom_type == mujoco.mjtGeom.mjGEOM_BOX)
        cyl = group & (model.geom_type == mujoco.mjtGeom.mjGEOM_CYLINDER)
        return cls(box_center=data.geom_xpos[box].copy(),
                   box_rotation=data.geom_xmat[box].reshape(-1, 3, 3).copy(),
                   box_half=model.geom_size[box].copy(),
                   cyl_center=data.geom_xpos[cyl].copy(), cyl_radius=model.geom_size[cyl, 0].copy(),
                   cyl_half_height=model.geom_size[cyl, 1].copy())

    def clearance(self, position: np.ndarray) -> float:
        """Horizontal distance (m) from the point position (3,) to the nearest obstacle that
        spans its height (negative inside one; inf if none): the 2-D cut the footprint sees."""
        local = np.einsum("bji,bj->bi", self.box_rotation, position - self.box_center)
        spans = np.abs(local[:, 2]) <= self.box_half[:, 2]
        q = np.abs(local[:, :2]) - self.box_half[:, :2]
        d_box = np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0)
        rel = position - self.cyl_center
        d_cyl = np.linalg.norm(rel[:, :2], axis=-1) - self.cyl_radius
        d_cyl = np.where(np.abs(rel[:, 2]) <= self.cyl_half_height, d_cyl, np.inf)
        return float(min(np.min(np.where(spans, d_box, np.inf), initial=np.inf),
                         np.min(d_cyl, initial=np.inf)))


class Lidar:
    """The 2-D LiDAR as `mj_multiRay` from the vehicle's position, horizontal, at its heading.

    Beam i at yaw - fov/2 + i fov / (num_beams - 1); obstacle group only, the vehicle's body
    excluded; a miss (or anything beyond range_m) reads range_m. Noise as `mjxnav.sim.lidar`:
    Gaussian range noise on returns, clipped to [0, range_m], then dropouts read range_m."""

    def __init__(self, lidar_config, vehicle_body: int, rng: np.random.Generator | None = None):
        cfg = lidar_config
        self.config = cfg
        n = cfg.num_beams
        self.fan = cfg.beam_angles()
        self.body = vehicle_body
        self.groups = np.zeros(6, np.uint8)
        self.groups[arena.OBSTACLE_GROUP] = 1
        self.vec = np.zeros((n, 3))
        self.geomid = np.zeros(n, np.int32)
        self.dist = np.zeros(n)
        self.rng = rng

    def scan(self, model, data, position: np.ndarray, yaw: float) -> np.ndarray:
        """Ranges (num_beams,) m."""

        cfg = self.config
        angles = yaw + self.fan
        self.vec[:, 0], self.vec[:, 1] = np.cos(angles), np.sin(angles)
        mujoco.mj_multiRay(model, data, position, self.vec.reshape(-1), self.groups, 1, self.body,
                           self.geomid, self.dist, None, cfg.num_beams, cfg.range_m)
        ranges = np.where(self.dist < 0, cfg.range_m, np.minimum(self.dist, cfg.range_m))
        if self.rng is not None and (cfg.noise_std_m > 0 or cfg.dropout_prob > 0):
            noisy = ranges + cfg.noise_std_m * self.rng.standard_normal(ranges.shape)
            ranges = np.where(ranges < cfg.range_m, np.clip(noisy, 0.0, cfg.range_m), ranges)
            ranges = np.where(self.rng.random(ranges.shape) < cfg.dropout_prob, cfg.range_m, ranges)
        return ranges


# ------------------------------------------------------------------------------ controller


@functools.lru_cache(maxsize=4)
def _controller(env_config: EnvConfig):
    """(NumPy gains, hover thrust (4,) N) of the vehicle in the exported scene, computed once
    (`control.Gains.create`, the only JAX here, before any flight)."""


    params = VehicleParams.from_model(mujoco.MjModel.from_xml_string(arena.to_mjcf(
        arena.empty_layout(env_config.arena), env_config.arena)))
    gains = control_numpy.gains_of(control.Gains.create(env_config.control, params))
    return gains, np.asarray(params.hover_thrust_n(), np.float64)


# ---------------------------------------------------------------------------------- flights


@dataclasses.dataclass
class Flights:
    """Outcomes of N trials flown in C MuJoCo; per-trial arrays (N,)."""

    success: np.ndarray
    collision: np.ndarray
    timeout: np.ndarray
    reached: np.ndarray
    length: np.ndarray  # steps flown
    final_position: np.ndarray  # (N, 3) m, where each trial ended
    observations: np.ndarray  # (M, obs_size) float32, every observation the policy read
    # (recorded with record_obs, else empty), for runtime checks
    wall_s: float
    timing_s: dict  # seconds spent in physics + controller, LiDAR, policy


def _layout_list(layouts) -> list:

    leaves = jax.tree_util.tree_map(np.asarray, layouts)
    n = leaves.start.shape[0]
    return [jax.tree_util.tree_map(lambda x, i=i: x[i], leaves) for i in range(n)]


def fly(act, layouts, env_config: EnvConfig, seed: int = 0, record_obs: bool = False) -> Flights:
    """Fly one episode per layout (Layout batch, leading axis N) in C MuJoCo.

    `act` maps observations (n, obs_size) float32 to actions (n, 2) in [-1, 1] (an
    onnxruntime session's run, or a `NumpyPolicy`); see the module docstring for the loop."""

    cfg = env_config
    obs_layout = observation.layout(cfg)
    gains, hover = _controller(cfg)
    trials = _layout_list(layouts)
    n = len(trials)
    models, datas, obstacles = [], [], []
    for lay in trials:
        model = mujoco.MjModel.from_xml_string(arena.to_mjcf(
            lay, cfg.arena, cfg.control.flight_height_m, cfg.goal_radius_m))
        if not np.isclose(model.opt.timestep, cfg.physics_dt_s):
            raise ValueError(f"scene timestep {model.opt.timestep} s is not {cfg.physics_dt_s} s")
        data = mujoco.MjData(model)
        data.act[:] = hover
        data.ctrl[:] = hover
        mujoco.mj_forward(model, data)
        models.append(model)
        datas.append(data)
        obstacles.append(SceneObstacles.of(model, data))
    # Moving cylinders (mocap bodies) follow NavEnv's motion: their paths, from the very JAX
    # function the env's step runs, computed before the loop.
    moving = {i: motion.mocap_ids(models[i], cfg.arena.max_cylinders)
              for i, lay in enumerate(trials) if motion.moves(lay)}
    paths = (motion.stage(cfg, True).trajectory(layouts, cfg.episode_steps) if moving
             else None)
    body = mujoco.mj_name2id(models[0], mujoco.mjtObj.mjOBJ_BODY, arena.VEHICLE_BODY)
    lidar = Lidar(cfg.lidar, body, np.random.default_rng(seed))
    goal = np.stack([lay.goal for lay in trials]).astype(np.float64)
    lo = np.stack([lay.bounds[0] for lay in trials])
    hi = np.stack([lay.bounds[1] for lay in trials])

    qpos = np.stack([d.qpos.copy() for d in datas])  # (N, 7): the free joint only
    qvel = np.stack([d.qvel.copy() for d in datas])  # (N, 6)
    ctrl = control_numpy.NumpyControllerState.create(gains, np.stack([lay.start_yaw for lay in trials]))
    prev_action = np.zeros((n, 2))

    memory = obs_layout.field("scan_memory") if cfg.scan_memory_frames else None
    history: dict[int, np.ndarray] = {}  # flight -> its scan memory's history (NavEnv's)

    def observe(i, position, velocity, yaw, action):
        ranges = lidar.scan(models[i], datas[i], position, yaw)
        values = {"goal": goal[i] - position[:2], "velocity": velocity[:2], "lidar": ranges,
                  "prev_action": action}
        if memory is not None:  # read before push, started from the first scan, as NavEnv
            past = history[i] if i in history else memory.start(ranges, np)
            values["scan_memory"] = memory.read(past)
            history[i] = memory.push(past, ranges, np)
        return obs_layout.encode(values, np, heading_rad=yaw)

    def observe_all(alive_idx):
        yaw = control_numpy.quat_yaw(qpos[:, 3:7])
        return np.stack([observe(i, qpos[i, :3], qvel[i, :3], yaw[i], prev_action[i])
                         for i in alive_idx])

    alive = np.ones(n, bool)
    result = {k: np.zeros(n, bool) for k in ("success", "collision", "timeout")}
    reached = np.linalg.norm(goal - qpos[:, :2], axis=-1) < cfg.goal_radius_m
    length = np.zeros(n, np.int32)
    final_position = qpos[:, :3].copy()
    recorded = []
    t_phys = t_lidar = t_policy = 0.0
    start = time.perf_counter()
    t0 = time.perf_counter()
    obs = observe_all(np.arange(n))
    t_lidar += time.perf_counter() - t0
    for step in range(1, cfg.episode_steps + 1):
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        if record_obs:
            recorded.append(obs)
        t0 = time.perf_counter()
        action = np.zeros((n, 2))
        action[idx] = np.clip(np.nan_to_num(np.asarray(act(obs.astype(np.float32)), np.float64)),
                              -1.0, 1.0)
        t1 = time.perf_counter()
        # As NavEnv._command: the action turned into the world frame by the yaw at the start
        # of the control period (in the "world" frame it is the command's direction itself).
        heading = control_numpy.quat_yaw(qpos[:, 3:7])
        command = obs_layout.command_to_world(action, heading, np) * cfg.max_speed_cmd_mps
        if cfg.collision_prevention.enabled:  # as NavEnv._command, from this period's scan
            ranges = np.full((n, cfg.lidar.num_beams), cfg.lidar.range_m)
            ranges[idx] = obs_layout.decode(obs.astype(np.float64), "lidar")
            command = safety.limit_command(cfg.collision_prevention, cfg.lidar, command, ranges,
                                           heading, qvel[:, :2], np)
        for i in idx:
            if i in moving:
                motion.write_mocap(datas[i], moving[i],
                                   trials[i].replace(cyl_center=paths[step - 1, i]))
        for k in range(cfg.substeps):
            if k % gains.velocity_period == 0:
                ctrl = control_numpy.velocity_stage(gains, ctrl, qpos[:, :3], qvel[:, :3], command)
            if k % gains.attitude_period == 0:
                ctrl = control_numpy.attitude_stage(gains, ctrl, qpos[:, 3:7])
            if k % gains.rate_period == 0:
                ctrl = control_numpy.rate_stage(gains, ctrl, qvel[:, 3:6])
            for i in idx:
                d = datas[i]
                d.ctrl[:] = ctrl.rotor_cmd[i]
                mujoco.mj_step(models[i], d)
                qpos[i] = d.qpos
                qvel[i] = d.qvel
        for i in idx:
            if i in moving:
                obstacles[i] = SceneObstacles.of(models[i], datas[i])
        t2 = time.perf_counter()
        prev_action = action
        position = qpos[idx, :3]
        xy = position[:, :2]
        inside = np.linalg.norm(goal[idx] - xy, axis=-1) < cfg.goal_radius_m
        reached[idx] |= inside
        finite = np.all(np.isfinite(qpos[idx]), axis=-1) & np.all(np.isfinite(qvel[idx]), axis=-1)
        clearance = np.array([obstacles[i].clearance(qpos[i, :3]) if ok else -np.inf
                              for i, ok in zip(idx, finite)]) - cfg.arena.vehicle_radius_m
        in_bounds = np.all((xy >= lo[idx]) & (xy <= hi[idx]), axis=-1)
        collided = ((clearance < 0) | ~in_bounds | (position[:, 2] < cfg.min_altitude_m)
                    | (position[:, 2] > cfg.max_altitude_m) | ~finite)
        truncated = (step >= cfg.episode_steps) & ~collided
        result["collision"][idx] = collided
        result["success"][idx] = truncated & inside
        result["timeout"][idx] = truncated & ~inside
        length[idx] = step
        final_position[idx] = position
        alive[idx[collided | truncated]] = False
        t_phys += t2 - t1
        t_policy += t1 - t0
        t0 = time.perf_counter()
        if alive.any():
            obs = observe_all(np.flatnonzero(alive))
        t_lidar += time.perf_counter() - t0
    return Flights(success=result["success"], collision=result["collision"],
                   timeout=result["timeout"], reached=reached, length=length,
                   final_position=final_position,
                   observations=np.concatenate(recorded or [np.zeros((0, observation.layout(cfg).size))]
                                               ).astype(np.float32),
                   wall_s=time.perf_counter() - start,
                   timing_s={"physics_and_controller": t_phys, "lidar_and_observation": t_lidar,
                             "policy": t_policy})


# -------------------------------------------------------------------------------- latency


def measure_latency(onnx_path: str | Path | None, npz_path: str | Path, repeats: int = 5000) -> dict:
    """Inference time per action (batch 1, seconds: median, 99th percentile, mean) of the
    onnxruntime session (one thread; skipped when `onnx_path` is None or "-") and of
    `NumpyPolicy`, in this process."""
    numpy_policy = NumpyPolicy.from_npz(npz_path)
    size = load_json(Path(npz_path).with_name(POLICY_JSON))["observation"]["size"]
    obs = np.random.default_rng(0).uniform(-1, 1, (1, size)).astype(np.float32)
    runners = {"numpy": lambda: numpy_policy(obs)}
    if onnx_path not in (None, "-"):
        session = onnx_session(onnx_path, threads=1)
        runners = {"onnxruntime": lambda: session.run(None, {"obs": obs}), **runners}
    out = {}
    for name, run in runners.items():
        for _ in range(200):
            run()
        times = np.empty(repeats)
        for i in range(repeats):
            t0 = time.perf_counter()
            run()
            times[i] = time.perf_counter() - t0
        out[name] = {"median_s": float(np.median(times)), "p99_s": float(np.percentile(times, 99)),
                     "mean_s": float(times.mean()), "repeats": repeats}
    return out


def latency_on_one_core(onnx_path: str | Path | None, npz_path: str | Path, repeats: int = 5000) -> dict:
    """`measure_latency` in a child process pinned to one CPU core, every thread pool (BLAS,
    OpenMP, onnxruntime) at one thread; adds the core and the runtime versions."""
    core = min(os.sched_getaffinity(0))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
           "MKL_NUM_THREADS": "1"}
    code = ("import json, os, sys; os.sched_setaffinity(0, {%d}); "
            "from mjxnav.deploy.sim2sim import measure_latency; "
            "print(json.dumps(measure_latency(sys.argv[1], sys.argv[2], int(sys.argv[3]))))" % core)
    done = subprocess.run([sys.executable, "-c", code, str(onnx_path or "-"), str(npz_path), str(repeats)],
                          env=env, capture_output=True, text=True, check=True)
    result = json.loads(done.stdout.strip().splitlines()[-1])
    versions = {"numpy": np.__version__}
    if onnx_path is not None:
        import onnxruntime

        versions["onnxruntime"] = onnxruntime.__version__
    return {**result, "core": core, "cpu": _cpu_name(), "versions": versions}


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


# ------------------------------------------------------------------------------ comparison


def _rates(success, collision, timeout) -> dict:
    n = len(success)
    out = {"trials": n}
    for name, hits in (("success", success), ("collision", collision), ("timeout", timeout)):
        k = int(np.sum(hits))
        out[f"{name}_rate"] = k / n
        out[f"{name}_ci95"] = list(wilson_interval(k, n))
    return out


def agree(a: dict, b: dict) -> bool:
    """Whether two success rates agree: each lies inside the other's 95 % interval."""
    inside = lambda r, ci: ci[0] - 1e-12 <= r <= ci[1] + 1e-12  # noqa: E731
    return (inside(a["success_rate"], b["success_ci95"])
            and inside(b["success_rate"], a["success_ci95"]))


def compare(policy: Policy, act, scenarios=DEFAULT_SCENARIOS, trials: int = 100, seed: int = 0,
            table3_jitter_m: float = TABLE3_JITTER_M, mjx_backend: str = "mjx",
            log=print) -> dict:
    """Fly `act` in C MuJoCo and the JAX policy in MJX on the same layouts of each scenario;
    {scenario: summary} (see the module docstring). Arena settings are the standard ones
    (`ArenaConfig()`), as in `mjxnav.evaluate.evaluate`."""

    env_config = dataclasses.replace(policy.env_config, arena=ArenaConfig(),
                                     backend=mjx_backend)
    env = NavEnv(env_config)
    out = {}
    for name in scenarios:
        jitter = table3_jitter_m if registry.get(name).fixed else 0.0
        layouts = scenario_layouts(name, trials, seed, env_config.arena, jitter)
        t0 = time.perf_counter()
        rollout = run_trials(policy, env, layouts, seed)
        o = {k: np.asarray(v) > 0 for k, v in rollout.outcome.items() if k in
             ("success", "collision", "timeout")}
        mjx_s = time.perf_counter() - t0
        flights = fly(act, layouts, env_config, seed)
        # Where each trial ended in the two engines (at each one's own last step).
        length = np.asarray(rollout.outcome["length"]).astype(int)
        mjx_end = np.asarray(rollout.position)[np.maximum(length - 1, 0), np.arange(trials)]
        gap = np.linalg.norm(flights.final_position - mjx_end, axis=-1)
        mjx = _rates(o["success"], o["collision"], o["timeout"])
        mujoco = _rates(flights.success, flights.collision, flights.timeout)
        out[name] = {
            "trials": trials, "start_jitter_m": jitter,
            "mjx": {**mjx, "wall_s": mjx_s},
            "mujoco": {**mujoco, "wall_s": flights.wall_s, "timing_s": flights.timing_s},
            "paired_outcome_differences": int(np.sum(
                (o["success"] != flights.success) | (o["collision"] != flights.collision))),
            "agree": agree(mjx, mujoco),
            "end_position_gap_m": {"median": float(np.median(gap)),
                                   "p95": float(np.percentile(gap, 95)), "max": float(gap.max())},
        }
        log(f"{name}: MJX {100 * mjx['success_rate']:.0f} %, C MuJoCo "
            f"{100 * mujoco['success_rate']:.0f} % ({trials} trials, {flights.wall_s:.0f} s in "
            f"C MuJoCo, {mjx_s:.0f} s in MJX)")
    return out


def markdown_table(summaries: dict, mjx_backend: str = "mjx") -> str:
    def pct(s, k):
        lo, hi = s[f"{k}_ci95"]
        return f"{100 * s[f'{k}_rate']:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}]"

    engine = "MJX" if mjx_backend == "mjx" else f"JAX ({mjx_backend})"
    rows = [f"| scenario | trials | success, {engine} [95 % CI] | success, C MuJoCo [95 % CI] | "
            f"collision, {engine} / C MuJoCo | trials with another outcome | end-position gap "
            "mm, median / 95th pct. / max | agree |",
            "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, s in summaries.items():
        trials = str(s["trials"]) + (f" (start +-{s['start_jitter_m']:g} m)"
                                     if s["start_jitter_m"] else "")
        rows.append(f"| {name} | {trials} | {pct(s['mjx'], 'success')} | "
                    f"{pct(s['mujoco'], 'success')} | {100 * s['mjx']['collision_rate']:.0f} % / "
                    f"{100 * s['mujoco']['collision_rate']:.0f} % | "
                    f"{s['paired_outcome_differences']} | "
                    + " / ".join(f"{1e3 * s['end_position_gap_m'][k]:.3g}" for k in ("median", "p95", "max"))
                    + f" | {'yes' if s['agree'] else '**no**'} |")
    return "\n".join(rows)


def results_markdown(doc: dict) -> str:
    """results.md from the results.json document: the comparison and the latency tables."""
    ordered = sorted(doc["scenarios"].items(), key=lambda kv: _order(kv[0]))
    md = markdown_table(dict(ordered), doc["mjx_backend"])
    latency = doc["latency_per_action"]
    if latency:
        md += (f"\n\nInference per action, batch 1, one CPU core ({latency['cpu']}):\n\n"
               + latency_table(latency))
    return md


def latency_table(latency: dict) -> str:
    rows = ["| runtime | median us | 99th percentile us | mean us |", "| --- | --- | --- | --- |"]
    for name in ("onnxruntime", "numpy"):
        t = latency[name]
        rows.append(f"| {name} | {1e6 * t['median_s']:.1f} | {1e6 * t['p99_s']:.1f} | "
                    f"{1e6 * t['mean_s']:.1f} |")
    return "\n".join(rows)
