"""mjxnav: mapless LiDAR quadrotor navigation with PPO, vectorized in JAX and MuJoCo MJX.

`mjxnav.NavEnv` is the brax environment (`mjxnav.brax_training_wrap` is the `wrap_env_fn`
that brax's own `ppo.train` needs for it); `mjxnav.config` holds every setting; the command-line
faces are `python -m mjxnav.<train|evaluate|bench|render|arena>`.
"""

__version__ = "0.1.0"


def __getattr__(name):
    # NavEnv pulls in mujoco and jax; keep `import mjxnav.config` light.
    if name == "NavEnv":
        from mjxnav.env import NavEnv

        return NavEnv
    if name == "brax_training_wrap":
        from mjxnav.brax_training import wrap

        return wrap
    raise AttributeError(f"module 'mjxnav' has no attribute {name!r}")
