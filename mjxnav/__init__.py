"""mjxnav: mapless LiDAR quadrotor navigation with PPO, vectorized in JAX and MuJoCo MJX.

`mjxnav.NavEnv` is the brax environment (`mjxnav.brax_training_wrap` is the `wrap_env_fn`
that brax's own `ppo.train` needs for it); `mjxnav.config` holds every setting; the command-line
faces are `python -m mjxnav.<train|sweep|evaluate|render|export|sim2sim|arena>`.

The package's layers, bottom up (no module imports one above it):
- `config` (every setting), `scenarios` (the registry of arena generators), `layout` (the
  obstacle arrays and their distance queries), `rotations`, `vehicle` (parameters, MJCF,
  rotor allocation, assets);
- `arena` (the generators and the MJCF/MJX scene), `lidar`, `control`, `quadrotor` (physics),
  `rewards`, `randomize`, `plots` (figures);
- `env` (the brax environment), `networks` (actor, critic and the `Policy` handle), `losses`,
  `ppo` (the jitted learner), `checkpoint`;
- `train`, `sweep`, `evaluate`, `planners`, `render`, `export`, `sim2sim`, `gym`,
  `brax_training`: what users run.
"""

import contextlib
import importlib.util
import io
import sys

__version__ = "0.1.0"


def _import_mjx_quietly() -> None:
    """Import `mujoco.mjx` with its Warp probe's two lines dropped.

    mujoco-mjx 3.17 tries its optional Warp backend on import and, where warp-lang is not
    installed (every CPU machine), prints "Failed to import warp: ..." and "Failed to import
    mujoco_warp: ..." to stdout: not an error, since mjxnav runs MJX's JAX implementation. Any
    other line the import prints is passed on."""
    if "mujoco.mjx" in sys.modules or importlib.util.find_spec("warp") is not None:
        return
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        import mujoco.mjx  # noqa: F401
    for line in buffer.getvalue().splitlines():
        if not line.startswith(("Failed to import warp:", "Failed to import mujoco_warp:")):
            print(line)


_import_mjx_quietly()

__all__ = ["NavEnv", "brax_training_wrap", "__version__"]


def __getattr__(name):
    # NavEnv pulls in mujoco and jax; keep `import mjxnav.config` light.
    if name == "NavEnv":
        from mjxnav.task.env import NavEnv

        return NavEnv
    if name == "brax_training_wrap":
        from mjxnav.deploy.brax_training import wrap

        return wrap
    raise AttributeError(f"module 'mjxnav' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
