"""Atomic checkpoints of a whole training state, and the saved policy format.

Checkpoint (`RUN_DIR/checkpoints/ckpt_<iteration>.npz`): every leaf of the `ppo.TrainState`
(parameters, Adam state, the batched environment state and the RNG) as `leaf_<i>` arrays in
flattening order, plus `meta` (JSON: format, iteration, env steps, the full config, versions).
Loading checks the leaves against a template (`jax.eval_shape(trainer.init, key)`), so a
checkpoint of another configuration fails with a clear `CheckpointError`, and resuming from
it continues bit for bit: nothing of the state lives outside the file.

Policy (`RUN_DIR/policy.npz` + `RUN_DIR/policy.json`): what a deployment needs and nothing
else. `policy.npz` holds plain float32 arrays named `actor/<layer>/kernel|bias`,
`critic/<layer>/kernel|bias` and `log_std`; `policy.json` says how to run them (`network`): an
MLP with LeakyReLU (slope 0.01) after each hidden layer, with `lidar_encoder="conv"` a 1-D
convolution of the ranges before it (`network.conv`: its strides, where the ranges lie and how
its features join the MLP's input; `mjxnav.learn.networks`), with `lidar_encoder="minpool"` the
ranges' sector minima in their place (`network.minpool`; a file without `lidar_encoder` is an
MLP's), with `lidar_encoder="convpool"` both (`network.conv`, `network.minpool` and
`network.mlp_input`: the minima, then the conv features), the observation layout
(`mjxnav.task.observation`: slices, meanings, scales, and the frame of the goal offset, velocity
and action: `obs_frame`), the action scale in m/s, and the full environment config (a file
written before `obs_frame` existed loads as the "world" frame it was trained in).
`load_policy` rebuilds the flax networks; on a robot, `numpy` alone can evaluate `actor` from
these two files.

Every file is written to a temporary name in the same folder and renamed into place, so an
interrupted write never leaves a half-written checkpoint or policy behind.
"""

from __future__ import annotations

import dataclasses
import datetime
import importlib.metadata as md
import io
import itertools
import json
import math
import os
import platform
import re
import socket
from pathlib import Path
from typing import Any

import jax
import numpy as np
from flax import traverse_util

from mjxnav.config import (
    EnvConfig,
    PPOConfig,
    TrainConfig,
    from_dict,
    pool_sectors,
    to_dict,
)
from mjxnav.io_safe import (  # noqa: F401 (atomic_write_json re-exported)
    BadJSON,
    atomic_write,
    atomic_write_json,
    claim_folder,
    load_json,
    parse_json,
)
from mjxnav.learn.networks import (
    Params,
    Policy,  # noqa: F401 (re-exported: load_policy returns it)
    critic_input_size,
    make_networks,
)
from mjxnav.task import observation

FORMAT = 1
"""Version of the checkpoint and policy formats."""


class CheckpointError(ValueError):
    """A checkpoint or policy is missing, unreadable or does not fit the configuration."""


class CheckpointDamaged(CheckpointError):
    """A checkpoint or policy file that cannot be read: truncated, empty, bit-flipped, not an .npz."""


class CheckpointVanished(CheckpointError):
    """A checkpoint that was listed but is gone when read: a running training rotated it away."""


class NonFiniteWeights(CheckpointError):
    """A policy or checkpoint whose weights hold NaN or inf."""


def check_finite_arrays(arrays, source) -> None:
    """NonFiniteWeights (one line naming the first bad array and `source`) unless every
    floating-point array of `arrays` (a dict of name -> array, or any pytree) is finite."""
    items = (arrays.items() if isinstance(arrays, dict)
             else enumerate(jax.tree_util.tree_leaves(arrays)))
    for name, x in items:
        x = np.asarray(x)
        if np.issubdtype(x.dtype, np.floating) and not np.all(np.isfinite(x)):
            bad = int(np.size(x) - np.count_nonzero(np.isfinite(x)))
            raise NonFiniteWeights(f"{source}: its weights hold NaN or inf ({bad} of the "
                                   f"{x.size} values of {name}): not a usable policy")


def versions() -> dict[str, str]:
    """Versions of Python and of the packages a result depends on."""

    out = {"python": platform.python_version()}
    for name in ("mjxnav", "jax", "jaxlib", "mujoco", "mujoco-mjx", "brax", "flax", "optax", "numpy"):
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            out[name] = "not installed"
    return out


def device_info() -> dict[str, Any]:
    """The machine and accelerator a run used."""
    devices = jax.devices()
    return {
        "backend": jax.default_backend(),
        "device_kind": devices[0].device_kind,
        "device_count": len(devices),
        "host": socket.gethostname(),
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
    }


def probe_writable(folder: str | Path) -> None:
    """Create `folder` and write and remove a probe file in it, so that an unwritable output
    fails before any work is done; raises the OSError of the first step that fails."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    probe = folder / f".write_test.{os.getpid()}"
    probe.write_bytes(b"")
    probe.unlink()


def run_dir_name(stem: str, root: str | Path = "runs") -> Path:
    """root/<stem>-<YYYYmmdd-HHMMSS>: the default folder of a training run or a sweep."""
    return Path(root) / f"{stem}-{datetime.datetime.now().strftime('%Y%m%d-%H%M%S')}"


def claim_run_dir(stem: str, root: str | Path = "runs") -> Path:
    """`run_dir_name(stem, root)` created with an atomic mkdir, so that two runs never share
    it: a -2, -3, ... suffix when another run took the name in the same second."""
    base = run_dir_name(stem, root)
    return claim_folder(base if i == 1 else base.with_name(f"{base.name}-{i}")
                        for i in itertools.count(1))


def jsonable(obj: Any) -> Any:
    """obj with numpy scalars and arrays turned into Python numbers, booleans and lists, tuples into
    lists, keys into strings and non-finite floats into None (JSON has no NaN)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        obj = obj.item()
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    """Every array of an .npz, read in full (so the zip CRC of each is checked), pickles refused."""
    if path.is_dir():
        raise CheckpointDamaged(f"{path} is a folder, not a file")
    if not path.is_file():
        raise CheckpointVanished(f"no such file: {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise ValueError("a bare .npy array, not an .npz archive")
            return {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise CheckpointVanished(f"no such file: {path}") from None
    except Exception as e:  # noqa: BLE001 - zipfile, numpy and EOF errors all mean: damaged
        try:
            size = path.stat().st_size
        except FileNotFoundError:
            raise CheckpointVanished(f"no such file: {path}") from None
        if size == 0:
            reason = "the file is empty (0 bytes)"
        elif "pickle" in str(e):
            # Not a zip archive, so numpy took it for a pickle: never suggest loading it as one.
            reason = "not an .npz archive (truncated, damaged or another kind of file)"
        else:
            reason = f"damaged or truncated ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})"
        raise CheckpointDamaged(f"cannot read {path}: {reason}; read with allow_pickle=False") from None


# ------------------------------------------------------------------------------ checkpoints

CHECKPOINT_DIR = "checkpoints"
_CKPT = re.compile(r"ckpt_(\d+)\.npz$")


def save_checkpoint(run_dir: str | Path, state, meta: dict[str, Any], keep: int = 2) -> Path:
    """Save a TrainState as RUN_DIR/checkpoints/ckpt_<iteration>.npz; keep the newest `keep`.
    Any pytree with () `iteration` and `env_steps` will do (a sweep's `mjxnav.sweep.SweepState`)."""
    leaves = jax.tree_util.tree_leaves(state)
    iteration = int(state.iteration)
    arrays = {f"leaf_{i:05d}": np.asarray(x) for i, x in enumerate(leaves)}
    full_meta = {"format": FORMAT, "iteration": iteration, "env_steps": int(state.env_steps),
                 "num_leaves": len(leaves), **meta}
    arrays["meta"] = np.frombuffer(json.dumps(full_meta).encode(), dtype=np.uint8)
    folder = Path(run_dir) / CHECKPOINT_DIR
    path = folder / f"ckpt_{iteration:09d}.npz"
    atomic_write(path, _npz_bytes(arrays))
    for old in list_checkpoints(run_dir)[:-keep]:
        old.unlink(missing_ok=True)
    return path


def list_checkpoints(run_dir: str | Path) -> list[Path]:
    """Checkpoints of a run, oldest first."""
    folder = Path(run_dir) / CHECKPOINT_DIR
    found = ([p for p in folder.glob("ckpt_*.npz") if _CKPT.search(p.name) and p.is_file()]
             if folder.is_dir() else [])
    return sorted(found, key=lambda p: int(_CKPT.search(p.name).group(1)))


def read_checkpoint_meta(path: str | Path) -> dict[str, Any]:
    """The JSON metadata of a checkpoint file."""
    arrays = _read_npz(Path(path))
    if "meta" not in arrays:
        raise CheckpointDamaged(f"{path} is not an mjxnav checkpoint (no meta)")
    try:
        meta = parse_json(arrays["meta"].tobytes(), "its metadata", finite=False)
    except BadJSON as e:
        raise CheckpointDamaged(f"{path}: its metadata is damaged ({e})") from None
    if not isinstance(meta, dict):
        raise CheckpointDamaged(f"{path}: its metadata is damaged (not a JSON object)")
    return meta


def load_checkpoint(path: str | Path, template):
    """Restore a state saved by `save_checkpoint` into the structure of `template` (a state or
    its `jax.eval_shape`). Raises CheckpointError if any leaf's shape or dtype differs."""
    path = Path(path)
    arrays = _read_npz(path)
    meta = read_checkpoint_meta(path)
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{path}: checkpoint format {meta.get('format')} is not {FORMAT}")
    leaves, treedef = jax.tree_util.tree_flatten(template)
    if meta["num_leaves"] != len(leaves):
        raise CheckpointError(f"{path} holds {meta['num_leaves']} arrays but this configuration "
                              f"needs {len(leaves)}: it was written by a different configuration "
                              "or another version of mjxnav")
    restored = []
    for i, ref in enumerate(leaves):
        if f"leaf_{i:05d}" not in arrays:
            raise CheckpointDamaged(f"{path}: array {i} is missing")
        x = arrays[f"leaf_{i:05d}"]
        if x.shape != tuple(ref.shape) or x.dtype != np.dtype(ref.dtype):
            raise CheckpointError(f"{path}: array {i} is {x.dtype}{list(x.shape)} but this "
                                  f"configuration needs {np.dtype(ref.dtype)}{list(ref.shape)}")
        restored.append(jax.numpy.asarray(x))
    return jax.tree_util.tree_unflatten(treedef, restored), meta


# ---------------------------------------------------------------------------------- policy

POLICY_ARRAYS = "policy.npz"
POLICY_JSON = "policy.json"


def _flat(tree, prefix: str) -> dict[str, np.ndarray]:
    flat = traverse_util.flatten_dict(tree["params"], sep="/")
    return {f"{prefix}/{k}": np.asarray(v, np.float32) for k, v in flat.items()}


def network_doc(ppo: PPOConfig, obs_layout: observation.ObservationLayout) -> dict:
    """policy.json's "network": how to run the actor's arrays of policy.npz (JSON-ready)."""
    doc = {
        "hidden_sizes": list(ppo.hidden_sizes),
        "activation": "leaky_relu(negative_slope=0.01) after every hidden layer; linear output",
        "layers": "actor/MLP_0/Dense_<i>: y = x @ kernel + bias, i = 0..len(hidden_sizes)",
        "action_std": ppo.action_std,
        "lidar_encoder": ppo.lidar_encoder,
    }
    lidar = obs_layout.slice("lidar") if ppo.lidar_encoder != "mlp" else None
    if ppo.lidar_encoder in ("conv", "convpool"):
        doc["conv"] = {
            "lidar_slice": [lidar.start, lidar.stop],
            "channels": list(ppo.conv_channels),
            "kernels": list(ppo.conv_kernels),
            "strides": list(ppo.conv_strides),
            "layers": "actor/LidarConv_0/Conv_<j>: kernel (width, in, out), bias (out,); "
                      "y[p, o] = bias[o] + sum_{k, c} x[p * stride + k, c] kernel[k, c, o], "
                      "VALID padding, leaky_relu(0.01) after every layer; x = obs[lidar_slice] "
                      "as (num_beams, 1)",
            "mlp_input": "concat(obs[:lidar_slice[0]], y of the last layer flattened "
                         "position-major (p * channels[-1] + o), obs[lidar_slice[1]:])",
        }
    if ppo.lidar_encoder in ("minpool", "convpool"):
        doc["minpool"] = {
            "lidar_slice": [lidar.start, lidar.stop],
            "pool_beams": int(ppo.pool_beams),
            "sectors": pool_sectors(lidar.stop - lidar.start, ppo.pool_beams),
            "mlp_input": "concat(obs[:lidar_slice[0]], m, obs[lidar_slice[1]:]) with m[s] = "
                         "min(x[s * pool_beams : (s + 1) * pool_beams]), x = obs[lidar_slice], "
                         "s = 0..sectors - 1 (the last sector holds the remainder)",
        }
    if ppo.lidar_encoder == "convpool":  # their own mlp_input would describe each branch alone
        del doc["conv"]["mlp_input"], doc["minpool"]["mlp_input"]
        doc["mlp_input"] = ("concat(obs[:lidar_slice[0]], minpool's m, conv's y of the last layer "
                            "flattened position-major, obs[lidar_slice[1]:]): both read "
                            "obs[lidar_slice]")
    return doc


def save_policy(out_dir: str | Path, params, config: TrainConfig, extra: dict | None = None) -> Path:
    """Write policy.npz and policy.json (see the module docstring) into out_dir."""
    out_dir = Path(out_dir)
    arrays = {**_flat(params.actor, "actor"), **_flat(params.critic, "critic"),
              "log_std": np.asarray(params.log_std, np.float32)}
    env = config.env
    obs_layout = observation.layout(env)
    doc = {
        "format": FORMAT,
        "network": network_doc(config.ppo, obs_layout),
        "observation": {
            "size": obs_layout.size,
            "layout": [f"{f.name} [{obs_layout.slice(f.name).start}:{obs_layout.slice(f.name).stop}]"
                       f": {f.meaning}" for f in obs_layout.fields],
            "fields": obs_layout.describe(),
            "goal_scale_m": env.goal_scale_m,
            "velocity_scale_mps": env.velocity_scale_mps,
            "lidar": to_dict(env.lidar),
        },
        "action": {"size": 2, "meaning": obs_layout.action_meaning("clip(actor mean, -1, 1)"),
                   "frame": obs_layout.frame, "max_speed_cmd_mps": env.max_speed_cmd_mps},
        "env_config": to_dict(env),
        "ppo_config": to_dict(config.ppo),
        "versions": versions(),
        **(extra or {}),
    }
    atomic_write(out_dir / POLICY_ARRAYS, _npz_bytes(arrays))
    atomic_write_json(out_dir / POLICY_JSON, doc)
    return out_dir / POLICY_ARRAYS


def _policy_env_steps(json_path: Path) -> int | None:
    try:
        steps = load_json(json_path).get("env_steps")
    except BadJSON:
        return None
    return steps if isinstance(steps, int) else None


def _load_from_run_dir(run_dir: Path, attempts: int = 3) -> Policy:
    """policy.json, unless a checkpoint newer than it exists (a resumed run that stopped before
    its end): then the newest checkpoint that reads, with a note saying so and why. A checkpoint
    that vanishes while it is read (a running training rotates them) is passed over for the
    next newest, and the folder listed again when every one listed has gone."""
    for attempt in range(attempts):
        try:
            return _load_newest(run_dir)
        except CheckpointVanished:
            if attempt == attempts - 1:
                raise
    raise AssertionError("unreachable")


def _load_newest(run_dir: Path) -> Policy:
    found = list_checkpoints(run_dir)
    policy_json = run_dir / POLICY_JSON
    skipped, vanished = [], 0
    if policy_json.is_file():
        policy_steps = _policy_env_steps(policy_json)
        newer = []
        for path in found:
            try:
                steps = read_checkpoint_meta(path).get("env_steps")
                if policy_steps is None:  # a policy.json not written by train: compare the times
                    if path.stat().st_mtime > policy_json.stat().st_mtime + 1.0:
                        newer.append(path)
                elif isinstance(steps, int) and steps > policy_steps:
                    newer.append(path)
            except (CheckpointError, FileNotFoundError):
                continue
        if not newer:
            return load_policy(policy_json)
        why = (f"newer than {policy_json.name} (env steps {policy_steps}): the run was resumed "
               f"and stopped before its end" if policy_steps is not None
               else f"written after {policy_json.name}")
        candidates = newer
    else:
        if not found:
            raise CheckpointError(f"{run_dir} holds neither {POLICY_JSON} nor checkpoints")
        why = f"no {POLICY_JSON} (the run has not finished)"
        candidates = found
    for path in reversed(candidates):
        try:
            policy = _policy_from_checkpoint(path)
            steps = read_checkpoint_meta(path).get("env_steps")
        except CheckpointVanished:
            vanished += 1  # rotated away by a running training: the next newest will do
            continue
        except CheckpointDamaged as e:
            skipped.append(f"skipped damaged {path.name} ({e})")
            continue
        note = f"using {path} (env steps {steps}): {why}"
        return dataclasses.replace(policy, note="; ".join([note, *skipped]))
    if policy_json.is_file():
        policy = load_policy(policy_json)
        return dataclasses.replace(policy, note="; ".join([f"using {policy_json}", *skipped]))
    if vanished:
        raise CheckpointVanished(f"every checkpoint of {run_dir} vanished while it was read")
    raise CheckpointError(f"no checkpoint of {run_dir} can be read: {'; '.join(skipped)}")


def load_policy(path: str | Path) -> Policy:
    """Load a policy from a run directory, its policy.npz/policy.json, or a checkpoint file.

    A run directory gives its final policy, unless a newer checkpoint exists (a resumed run
    that stopped early), or its newest checkpoint if it has no final policy; `Policy.note` says
    which file was used when it is not policy.json. Any unreadable file raises a one-line
    CheckpointError.
    """

    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"policy not found: {path}")
    if path.is_dir():
        return _load_from_run_dir(path)
    if path.suffix == ".npz" and _CKPT.search(path.name):
        return _policy_from_checkpoint(path)
    json_path = path if path.suffix == ".json" else path.with_name(POLICY_JSON)
    npz_path = path.with_name(POLICY_ARRAYS) if path.suffix == ".json" else path
    try:
        doc = load_json(json_path, object_only=False)
    except BadJSON as e:
        raise CheckpointError(str(e)) from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise CheckpointError(f"{json_path}: policy format "
                              f"{doc.get('format') if isinstance(doc, dict) else None} is not {FORMAT}")
    for key in ("env_config", "ppo_config"):
        if not isinstance(doc.get(key), dict):
            raise CheckpointError(f"{json_path} has no {key}: not a policy written by mjxnav")
    try:
        env_config = from_dict(EnvConfig, doc["env_config"])
        ppo_config = from_dict(PPOConfig, doc["ppo_config"])
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{json_path}: its configuration does not load ({e})") from None
    arrays = _read_npz(npz_path)
    check_finite_arrays(arrays, npz_path)
    try:
        networks = make_networks(observation.layout(env_config).size, 2, ppo_config,
                                 critic_input_size(env_config, ppo_config),
                                 observation.layout(env_config))
    except ValueError as e:
        raise CheckpointError(f"{json_path}: its configuration does not load ({e})") from None

    def tree(prefix):
        flat = {k[len(prefix) + 1:]: jax.numpy.asarray(v) for k, v in arrays.items()
                if k.startswith(prefix + "/")}
        return {"params": traverse_util.unflatten_dict(flat, sep="/")}

    if "log_std" not in arrays:
        raise CheckpointError(f"{npz_path} does not match the network that {json_path} describes")
    params = Params(actor=tree("actor"), critic=tree("critic"), log_std=jax.numpy.asarray(arrays["log_std"]))
    template = jax.eval_shape(networks.init, jax.random.PRNGKey(0))
    got = jax.tree_util.tree_map(lambda x: (x.shape, x.dtype), params)
    want = jax.tree_util.tree_map(lambda x: (x.shape, x.dtype), template)
    if jax.tree_util.tree_structure(got) != jax.tree_util.tree_structure(want) or got != want:
        raise CheckpointError(f"{npz_path} does not match the network that {json_path} describes")
    return Policy(networks, params, env_config, ppo_config, str(npz_path))


def _policy_from_checkpoint(path: Path) -> Policy:

    meta = read_checkpoint_meta(path)
    if "sweep_members" in meta:
        raise CheckpointError(f"{path} is a checkpoint of a sweep's {len(meta['sweep_members'])} "
                              "members: a finished sweep keeps each member's policy in members/<name>/")
    try:
        config = from_dict(TrainConfig, meta["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: its configuration does not load ({e})") from None
    networks = make_networks(observation.layout(config.env).size, 2, config.ppo,
                             critic_input_size(config.env, config.ppo),
                             observation.layout(config.env))
    template = jax.eval_shape(networks.init, jax.random.PRNGKey(0))
    n_params = len(jax.tree_util.tree_leaves(template))
    arrays = _read_npz(path)
    if any(f"leaf_{i:05d}" not in arrays for i in range(n_params)):
        raise CheckpointDamaged(f"{path}: parameter arrays are missing")
    # TrainState flattens params first, so the checkpoint's first leaves are the policy's.
    leaves = [jax.numpy.asarray(arrays[f"leaf_{i:05d}"]) for i in range(n_params)]
    for got, want in zip(leaves, jax.tree_util.tree_leaves(template)):
        if got.shape != want.shape:
            raise CheckpointError(f"{path}: parameters do not match its own config")
    check_finite_arrays({f"leaf_{i:05d}": x for i, x in enumerate(leaves)}, path)
    params = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(template), leaves)
    return Policy(networks, params, config.env, config.ppo, str(path))
