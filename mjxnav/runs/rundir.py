"""Run directories: default names, the lock a training holds while it writes, the checks made
before anything is written, and the state a `--resume` starts from."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np

from mjxnav.config import (
    ConfigError,
    TrainConfig,
    from_dict,
    to_dict,
)
from mjxnav import io_safe
from mjxnav.errors import UsageError
from mjxnav.learn import checkpoint as ckpt
from mjxnav.sim import quadrotor

LOCK_FILE = io_safe.LOCK_FILE


def lock_run_dir(run_dir: Path, what: str = "training") -> None:
    """Hold an exclusive lock on RUN_DIR/.lock until `unlock_run_dir` or the process ends
    (`mjxnav.io_safe.lock_folder`: a symbolic link there is refused, and nothing is
    truncated). UsageError if another process holds it or the lock cannot be taken."""
    try:
        io_safe.lock_folder(run_dir)
    except io_safe.LockHeld as e:
        raise UsageError(f"run_dir {run_dir} is in use by another {what} ({e.holder}): wait for "
                         "it to end or pick another folder") from None
    except io_safe.UnsafeOutput as e:
        raise UsageError(str(e)) from None
    except OSError as e:
        raise UsageError(f"run_dir {run_dir} is not writable: {e.strerror or e}") from None


def unlock_run_dir(run_dir: Path) -> None:
    io_safe.unlock_folder(run_dir)


def _check_writable(folder: Path, what: str) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".write_test.{os.getpid()}"
        probe.write_text("ok")
        probe.unlink()
    except OSError as e:
        raise UsageError(f"{what} {folder} is not writable: {e.strerror or e}") from None


def default_run_dir(cfg: TrainConfig, preset_name: str) -> Path:
    """runs/<preset>-<scenario>-s<seed>-<time>, claimed by `checkpoint.claim_run_dir`."""
    scenario_name = cfg.env.scenario.replace(':', '').replace(',', '+')
    return ckpt.claim_run_dir(f"{preset_name}-{scenario_name}-s{cfg.seed}")


def check_model_timestep(cfg: TrainConfig) -> TrainConfig:
    """cfg, or a UsageError if env.physics_dt_s is not the vehicle model's timestep."""
    check_physics_dt(cfg.env.physics_dt_s)
    return cfg


def check_physics_dt(physics_dt_s: float) -> None:
    """A UsageError if `physics_dt_s` is not the vehicle model's timestep. The command line checks
    it before the config is built, whose own checks would blame the controller rates instead."""

    try:
        path = quadrotor.quadrotor_xml_path()
        dt = float(quadrotor.load_model(path).opt.timestep)
    except (FileNotFoundError, ValueError) as e:
        raise UsageError(str(e).splitlines()[0]) from None
    if not np.isclose(dt, physics_dt_s, rtol=1e-9, atol=0):
        raise UsageError(f"env.physics_dt_s must equal the vehicle model's timestep {dt:g} s "
                         f"({path.name}) (got {physics_dt_s!r})")


def prepare_run_dir(cfg: TrainConfig, preset_name: str, lock: bool = True) -> Path:
    """Create a fresh run directory (refusing to overwrite another run), lock it, and check it
    and its checkpoints/ are writable."""
    try:
        if cfg.run_dir:
            run_dir = Path(cfg.run_dir)
            if (run_dir / "config.json").exists():
                raise UsageError(f"run_dir {run_dir} already holds a run: use --resume {run_dir} "
                                 "or another --run-dir")
            run_dir.mkdir(parents=True, exist_ok=True)
        else:
            run_dir = default_run_dir(cfg, preset_name)
    except OSError as e:
        raise UsageError(f"run_dir {cfg.run_dir or 'runs/'} is not writable: {e.strerror or e}") from None
    _check_writable(run_dir, "run_dir")
    if lock:
        lock_run_dir(run_dir)
        if (run_dir / "config.json").exists():  # another training got there between the checks
            unlock_run_dir(run_dir)
            raise UsageError(f"run_dir {run_dir} already holds a run: use --resume {run_dir} "
                             "or another --run-dir")
    _check_writable(run_dir / ckpt.CHECKPOINT_DIR, "checkpoint folder")
    return run_dir


# ------------------------------------------------------------------------------- training


def _same_run(saved: dict, current: dict) -> bool:
    """Whether a checkpoint's config matches the current one up to the run length."""
    def norm(c):
        try:  # fields added since the checkpoint was written take their defaults
            c = to_dict(from_dict(TrainConfig, c))
        except (ConfigError, TypeError, ValueError):
            pass
        c = json.loads(json.dumps(c))
        c.get("ppo", {}).pop("total_timesteps", None)
        c.pop("progress", None)
        return c
    return norm(saved) == norm(current)


def load_resume_state(run_dir: Path, template, config: dict):
    """(state, checkpoint meta, path) from the newest checkpoint of run_dir that loads into
    `template` (the state's structure, e.g. `jax.eval_shape(trainer.init, key)`). Damaged
    files (truncated, empty, bit-flipped) are reported, moved aside to `<name>.damaged`, and the
    next older one is tried; a checkpoint of another configuration is refused."""
    found = ckpt.list_checkpoints(run_dir)
    if not found:
        raise UsageError(f"--resume: {run_dir} has no checkpoint to resume from")
    damaged = []
    for path in reversed(found):
        try:
            saved = ckpt.read_checkpoint_meta(path)
            if not _same_run(saved.get("config", {}), config):
                raise UsageError(f"--resume: {path} was written with another configuration")
            state, meta = ckpt.load_checkpoint(path, template)
        except ckpt.CheckpointDamaged as e:
            aside = path.with_name(path.name + ".damaged")
            os.replace(path, aside)
            print(f"warning: checkpoint {path.name} is damaged ({e}); moved it to {aside.name}, "
                  "trying the next older one", file=sys.stderr)
            damaged.append(path.name)
            continue
        if damaged:
            print(f"resuming from {path.name}, the newest intact checkpoint (damaged: "
                  f"{', '.join(damaged)})", file=sys.stderr)
        return state, meta, path
    raise UsageError(f"--resume: every checkpoint of {run_dir} is damaged ({', '.join(damaged)}, "
                     "moved aside as *.damaged): nothing to resume from")
