"""A video or still of one flight of a policy (`python -m mjxnav.render`, `mjxnav.cli.render`):
the recorded flight, MuJoCo (EGL) or matplotlib frames, and the GIF / MP4 / PNG writers."""

from __future__ import annotations

import collections
import dataclasses
import itertools
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.patches import Circle
from PIL import Image

from mjxnav import evaluation
from mjxnav.io_safe import atomic_output
from mjxnav.learn import rollout
from mjxnav.sim import arena, motion, rotations
from mjxnav.task.env import NavEnv
from mjxnav.viz import plots

SUFFIXES = (".mp4", ".gif", ".png")
RENDERERS = ("auto", "mujoco", "matplotlib")

_GL_PROBE = (
    "import mujoco\n"
    "m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size=\".1\"/></worldbody></mujoco>')\n"
    "r = mujoco.Renderer(m, 16, 16)\n"
    "r.update_scene(mujoco.MjData(m))\n"
    "r.render()\n"
)


@dataclasses.dataclass(frozen=True)
class Flight:
    """One recorded flight, numpy. K = recorded instants (the start, then one per step)."""

    layout: object
    """The Layout flown (numpy leaves, unbatched)."""
    position: np.ndarray
    """(K, 3) m, vehicle position: the start, then the end of each step."""
    quat: np.ndarray
    """(K, 4) attitude (w, x, y, z), body -> world."""
    ranges: np.ndarray
    """(K, B) m, the LiDAR scan taken at each recorded position."""
    outcome: str
    """success, collision or timeout."""
    reached_step: int
    """Index into the instants at which the goal was first reached; -1 if never."""
    control_period_s: float
    cylinders: np.ndarray | None = None
    """(K, C, 2) m, the cylinders' centers at each instant (`cylinders_over_time`), or None
    when none moves."""


# ------------------------------------------------------------------------------ recording


def record_flight(policy, scenario: str = "env1", trial: int = 0, seed: int = 0,
                  deterministic: bool = True, env=None) -> Flight:
    """Fly trial `trial` of `scenario`'s evaluation layouts (as `mjxnav.evaluate`) with the policy.

    One episode, stepped in a jitted `lax.scan` over `episode_steps` (`mjxnav.learn.rollout`);
    instants after the episode ended are dropped.
    """


    env = env or NavEnv(policy.env_config)
    cfg = env.config
    layouts = evaluation.scenario_layouts(scenario, trial + 1, seed, cfg.arena)
    layout = jax.tree_util.tree_map(lambda a: a[trial], layouts)
    if motion.moves(layout) and not env.motion.moving:
        env = evaluation.moving_env(env)

    def ranges_of(obs):
        return env.obs_layout.decode(obs, "lidar")

    @jax.jit
    def fly(params, layout, key):
        k_reset, k_act = jax.random.split(key)
        state = env.reset_to(layout, k_reset)
        kin = env.vehicle.kinematics(state.pipeline_state)

        def act(state, step_key):
            return policy.networks.act(params, state.obs, step_key, deterministic)

        def record(step: rollout.Step):
            state = step.next_state
            done = state.done > 0
            # On the step an episode ends, obs already belongs to the next episode: keep the
            # last scan of this one (final_obs) and the attitude of the reset state is unused.
            quat = env.vehicle.kinematics(state.pipeline_state).quat
            ranges = ranges_of(jnp.where(done, state.info["final_obs"], state.obs))
            return (state.info["nav"].final_position, quat, ranges, step.alive, done,
                    state.metrics["episode/success"], state.metrics["episode/collision"],
                    jnp.where(done, state.metrics["episode/reached"] > 0, state.info["nav"].reached))

        unroll = rollout.rollout(env.step, rollout.stateless(act), state, k_act, cfg.episode_steps,
                                 record=record)
        return kin.position, kin.quat, ranges_of(state.obs), unroll.records

    pos0, quat0, ranges0, out = jax.device_get(fly(policy.params, layout, jax.random.PRNGKey(seed)))
    position, quat, ranges, alive, done, success, collision, reached = (np.asarray(x) for x in out)
    steps = int(alive.sum())
    end = steps - 1
    quat = quat[:steps].copy()
    if done[end] and steps > 1:
        quat[end] = quat[end - 1]  # the reset state's attitude replaced the last one
    elif done[end]:
        quat[end] = quat0
    outcome = "success" if success[end] > 0 else "collision" if collision[end] > 0 else "timeout"
    reached_now = reached[:steps]
    reached_step = int(np.argmax(reached_now)) + 1 if reached_now.any() else -1
    layout = jax.tree_util.tree_map(np.asarray, layout)
    return Flight(
        layout=layout,
        cylinders=cylinders_over_time(layout, steps + 1, cfg) if motion.moves(layout) else None,
        position=np.concatenate([pos0[None], position[:steps]]),
        quat=np.concatenate([quat0[None], quat]),
        ranges=np.concatenate([ranges0[None], ranges[:steps]]),
        outcome=outcome,
        reached_step=reached_step,
        control_period_s=cfg.control_period_s,
    )


def frame_instants(flight: Flight, fps: float, hover_s: float | None = 1.0) -> np.ndarray:
    """Indices of the instants to draw at `fps` frames per second of flight time, up to the
    end of the flight or `hover_s` seconds after the first goal reach (None: to the end)."""
    k = len(flight.position)
    last = k - 1
    if hover_s is not None and flight.reached_step >= 0:
        last = min(last, flight.reached_step + int(round(hover_s / flight.control_period_s)))
    every = max(1, int(round(1.0 / (fps * flight.control_period_s))))
    instants = np.arange(0, last + 1, every)
    return instants if instants[-1] == last else np.append(instants, last)


def _yaw(quat) -> float:
    """Heading (rad) of a (4,) attitude quaternion, as a Python float."""

    return float(rotations.quat_yaw(np.asarray(quat, np.float32)))


# ----------------------------------------------------------------------- matplotlib frames


def cylinders_over_time(layout, instants: int, env_config) -> np.ndarray:
    """(instants, C, 2) m: the cylinders of one (numpy) layout at the start and after each
    control step, moved by NavEnv's motion (`mjxnav.sim.motion.advance`, its NumPy twin)."""
    out = [np.asarray(layout.cyl_center)]
    for _ in range(instants - 1):
        layout = motion.advance(layout, env_config.control_period_s,
                                env_config.arena.wall_thickness_m, np)
        out.append(np.asarray(layout.cyl_center))
    return np.stack(out)


def matplotlib_frames(flight: Flight, env_config, instants, width: int = 560,
                      height: int = 560, beam_every: int = 4):
    """Yield (H, W, 3) uint8 top-down frames (no GL needed): arena, path so far, the scan of
    the instant, the vehicle with its heading."""


    cfg = env_config
    dpi = 100
    fig = plots.new_figure(width / dpi, height / dpi, dpi)
    fig.set_layout_engine(None)
    fig.subplots_adjust(left=0.1, right=0.97, bottom=0.09, top=0.93)
    ax = fig.add_subplot()
    lay = flight.layout
    moving = [] if flight.cylinders is None else [
        i for i in range(len(lay.cyl_valid)) if lay.cyl_valid[i] and np.any(lay.cyl_velocity[i])]
    plots.draw_layout(ax, lay.replace(cyl_valid=lay.cyl_valid & ~np.isin(
        np.arange(len(lay.cyl_valid)), moving)), cfg.goal_radius_m, margin_m=0.4)
    circles = {i: ax.add_patch(Circle(lay.cyl_center[i], lay.cyl_radius[i],
                                            fc=plots.CYLINDER_COLOR, ec="none", zorder=2))
               for i in moving}
    path_line, = ax.plot([], [], color="0.25", lw=1.2, zorder=3)
    beams = LineCollection([], linewidths=0.5, alpha=0.6, zorder=3)
    ax.add_collection(beams)
    hits, = ax.plot([], [], ".", ms=2, color=plots.BEAM_HIT_COLOR, zorder=4)
    body, = ax.plot([], [], marker=(3, 0, 0), ms=11, color="black", ls="none", zorder=5)
    title = ax.set_title("", fontsize=9)
    idx = np.arange(0, cfg.lidar.num_beams, max(1, beam_every))
    for t in instants:
        p = flight.position[t]
        yaw = _yaw(flight.quat[t])
        ends = plots.beam_endpoints(p, yaw, flight.ranges[t], cfg.lidar.fov_deg)
        hit = flight.ranges[t] < cfg.lidar.range_m * (1 - 1e-6)
        beams.set_segments(np.stack([np.broadcast_to(p[:2], ends[idx].shape), ends[idx]], 1))
        beams.set_colors(list(np.where(hit[idx], plots.BEAM_HIT_COLOR, plots.BEAM_MISS_COLOR)))
        hits.set_data(ends[hit, 0], ends[hit, 1])
        path_line.set_data(flight.position[: t + 1, 0], flight.position[: t + 1, 1])
        for i, circle in circles.items():
            circle.set_center(flight.cylinders[t, i])
        body.set_data([p[0]], [p[1]])
        body.set_marker((3, 0, np.degrees(yaw) - 90))
        speed = np.linalg.norm(np.diff(flight.position[max(t - 1, 0): t + 1, :2], axis=0)) / cfg.control_period_s \
            if t > 0 else 0.0
        title.set_text(f"t = {t * cfg.control_period_s:5.2f} s   speed {speed:4.2f} m/s   "
                       f"{100 * hit.mean():3.0f} % returns   [{flight.outcome}]")
        yield plots.to_rgb(fig)


# -------------------------------------------------------------------------- MuJoCo frames


def gl_available(timeout_s: float = 120.0) -> tuple[bool, str]:
    """Whether MuJoCo can make an offscreen GL context here (tried in a subprocess, so that a
    crashing driver cannot take this process down), and a one-line reason if not."""
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    try:
        proc = subprocess.run([sys.executable, "-c", _GL_PROBE], env=env, capture_output=True,
                              text=True, timeout=timeout_s)
    except (OSError, subprocess.TimeoutExpired) as e:
        return False, f"GL probe failed: {e}"
    if proc.returncode == 0:
        return True, ""
    lines = [line.strip() for line in proc.stderr.splitlines() if line.strip()]
    reason = next((line for line in reversed(lines) if "Error" in line), lines[-1] if lines else "")
    return False, f"no GL context (MUJOCO_GL={env['MUJOCO_GL']}): {reason[:160]}"


def _add_segment(scene, p0, p1, rgba, width: float) -> None:
    """Append a line from p0 to p1 (3,) to an mjvScene, if it has room."""

    if scene.ngeom >= scene.maxgeom:
        return
    geom = scene.geoms[scene.ngeom]
    mujoco.mjv_initGeom(geom, mujoco.mjtGeom.mjGEOM_LINE, np.zeros(3), np.zeros(3), np.zeros(9),
                        np.asarray(rgba, np.float32))
    mujoco.mjv_connector(geom, mujoco.mjtGeom.mjGEOM_LINE, width, np.asarray(p0, np.float64),
                         np.asarray(p1, np.float64))
    scene.ngeom += 1


def decorate_scene(scene, flight: Flight, t: int, env_config, beam_every: int = 4,
                   trail_points: int = 200) -> None:
    """Add the scan of instant t (red: return, pale blue: nothing in range) and the path so far
    to an mjvScene, at the flight height."""
    cfg = env_config

    p = flight.position[t]
    ends = plots.beam_endpoints(p, _yaw(flight.quat[t]), flight.ranges[t], cfg.lidar.fov_deg)
    hit = flight.ranges[t] < cfg.lidar.range_m * (1 - 1e-6)
    for i in range(0, cfg.lidar.num_beams, max(1, beam_every)):
        rgba = (0.9, 0.15, 0.1, 0.8) if hit[i] else (0.6, 0.7, 0.85, 0.35)
        _add_segment(scene, p, (*ends[i], p[2]), rgba, 1.0)
    step = max(1, (t + 1) // trail_points)
    trail = flight.position[: t + 1: step]
    for a, b in zip(trail[:-1], trail[1:]):
        _add_segment(scene, a, b, (0.1, 0.1, 0.1, 1.0), 3.0)


def mujoco_frames(flight: Flight, env_config, instants, width: int = 480, height: int = 480,
                  cameras=("top", "chase"), beam_every: int = 4):
    """Yield (H, W * len(cameras), 3) uint8 frames from MuJoCo's renderer (needs GL; set
    MUJOCO_GL before mujoco is first imported). The vehicle is posed from the recorded
    position and attitude; the arena is `arena.to_mjcf` of the flight's layout."""


    cfg = env_config
    xml = arena.to_mjcf(flight.layout, cfg.arena, cfg.control.flight_height_m, cfg.goal_radius_m)
    model = mujoco.MjModel.from_xml_string(xml)
    # The parked obstacle slots (1 km away) inflate the model's extent, and with it the near
    # clipping plane (znear * extent) beyond the whole arena: size the view to the arena.
    bounds = np.asarray(flight.layout.bounds)
    model.stat.extent = float(np.linalg.norm(bounds[1] - bounds[0])) / 2 + 1.0
    model.stat.center[:] = (*np.mean(bounds, axis=0), cfg.control.flight_height_m)
    # The arena's own light is enough: a dimmer headlight keeps the floor from washing out, and
    # see-through obstacles keep the chase camera (2 m behind) useful next to a wall.
    model.vis.headlight.diffuse[:] = 0.35
    model.vis.headlight.ambient[:] = 0.25
    for material in ("arena_wall", "arena_cylinder"):
        mat = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, material)
        if mat >= 0:
            model.mat_rgba[mat, 3] = 0.55
    model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), width)
    model.vis.global_.offheight = max(int(model.vis.global_.offheight), height)
    data = mujoco.MjData(model)
    joint = int(model.body_jntadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, arena.VEHICLE_BODY)])
    adr = int(model.jnt_qposadr[joint])
    mocap = None if flight.cylinders is None else motion.mocap_ids(model, cfg.arena.max_cylinders)
    with mujoco.Renderer(model, height, width) as renderer:
        for t in instants:
            data.qpos[adr:adr + 3] = flight.position[t]
            data.qpos[adr + 3:adr + 7] = flight.quat[t]
            if mocap is not None:  # the moving cylinders (mocap bodies) where they were at t
                motion.write_mocap(data, mocap, flight.layout.replace(cyl_center=flight.cylinders[t]))
            mujoco.mj_kinematics(model, data)
            mujoco.mj_camlight(model, data)
            views = []
            for camera in cameras:
                renderer.update_scene(data, camera=camera)
                # Shadows and reflections double the cost of software GL and add little here.
                renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
                renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
                decorate_scene(renderer.scene, flight, t, cfg, beam_every)
                views.append(renderer.render())
            yield np.concatenate(views, axis=1)


# ------------------------------------------------------------------------------- writers


def ffmpeg_executable() -> str | None:
    """An ffmpeg executable: on PATH, or bundled with imageio-ffmpeg; None if neither."""
    found = shutil.which("ffmpeg")
    if found:
        return found
    try:
        import imageio_ffmpeg

        return imageio_ffmpeg.get_ffmpeg_exe()
    except (ImportError, RuntimeError):
        return None


def _even(frame: np.ndarray) -> np.ndarray:
    h, w = frame.shape[:2]
    return np.pad(frame, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")


def write_mp4(path: Path, frames, fps: float, ffmpeg: str) -> Path:
    """Pipe RGB frames into ffmpeg (H.264, yuv420p)."""
    frames = iter(frames)
    first = _even(next(frames))
    h, w = first.shape[:2]
    cmd = [ffmpeg, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s",
           f"{w}x{h}", "-r", f"{fps:g}", "-i", "-", "-pix_fmt", "yuv420p", "-vcodec", "libx264",
           str(path)]
    proc = subprocess.Popen(cmd, stdin=subprocess.PIPE)
    try:
        proc.stdin.write(first.tobytes())
        for frame in frames:
            proc.stdin.write(_even(frame).tobytes())
    finally:
        proc.stdin.close()
        code = proc.wait()
    if code:
        raise RuntimeError(f"ffmpeg exited with status {code}")
    return path


def write_gif(path: Path, frames, fps: float) -> Path:
    """An animated GIF through Pillow, looping."""

    images = [Image.fromarray(f).quantize(colors=128, method=Image.Quantize.MEDIANCUT) for f in frames]
    if not images:
        raise ValueError("no frames to write")
    images[0].save(path, format="GIF", save_all=True, append_images=images[1:], duration=int(round(1000 / fps)),
                   loop=0, optimize=True)
    return path


def write_png(path: Path, frames) -> Path:
    """The last frame as a PNG."""

    last = collections.deque(frames, maxlen=1)
    if not last:
        raise ValueError("no frames to write")
    Image.fromarray(last[0]).save(path, format="PNG")
    return path


def write_output(path: str | Path, frames, fps: float) -> tuple[Path, str]:
    """Write frames by the path's suffix (see the module docstring), atomically
    (`mjxnav.io_safe.atomic_output`: a full disk leaves no truncated file); returns (path
    written, a note: empty, or why another format was written)."""
    path = Path(path)
    note, ffmpeg = "", None
    if path.suffix not in (".png", ".gif") and (ffmpeg := ffmpeg_executable()) is None:
        path = path.with_suffix(".gif")
        note = f"no MP4 encoder (ffmpeg, or pip install imageio-ffmpeg): wrote {path} instead"

    def write(tmp: Path, frames) -> None:
        if path.suffix == ".png":
            write_png(tmp, frames)
        elif path.suffix == ".gif":
            write_gif(tmp, frames, fps)
        else:
            write_mp4(tmp, frames, fps, ffmpeg)

    with atomic_output(path) as tmp:
        write(tmp, frames)
    return path, note


def render(flight: Flight, env_config, out: str | Path, renderer: str = "auto", fps: float = 20.0,
           hover_s: float | None = 1.0, width: int = 480, height: int = 480,
           cameras=("top", "chase")) -> tuple[Path, str, str]:
    """Render a recorded flight to `out`; returns (path written, renderer used, notes).

    With `renderer="auto"`, MuJoCo is tried and any failure falls back to matplotlib, the note
    saying why; with `renderer="mujoco"` a failure raises RuntimeError with the reason.
    """
    instants = frame_instants(flight, fps, hover_s)
    if Path(out).suffix == ".png":
        instants = instants[-1:]
    notes = []
    used = "matplotlib"
    if renderer in ("auto", "mujoco"):
        try:
            # Render the first frame here: GL failures show up at once, before any file is written.
            stream = mujoco_frames(flight, env_config, instants, width, height, cameras)
            frames = itertools.chain([next(stream)], stream)
            used = "mujoco"
        except Exception as e:  # noqa: BLE001 - any GL failure means: draw without GL
            if renderer == "mujoco":
                raise RuntimeError(f"MuJoCo rendering failed ({type(e).__name__}: "
                                   f"{str(e)[:120]})") from None
            notes.append(f"MuJoCo rendering failed ({type(e).__name__}: {str(e)[:120]}); "
                         "using the matplotlib top-down view")
    if used == "matplotlib":
        frames = matplotlib_frames(flight, env_config, instants, width=max(width, 400),
                                   height=max(height, 400))
    path, note = write_output(out, frames, fps)
    if note:
        notes.append(note)
    return path, used, "; ".join(notes)
