"""The deterministic policy as an ONNX graph, and a NumPy runner of the same policy.

`python -m mjxnav.export --policy RUN_DIR [--out policy.onnx]` writes the actor's mean as one
ONNX graph: input `obs` [B, observation_size] float32 (423 values, the layout of
`mjxnav.task.observation`), output `action` [B, 2] float32 = clip(actor mean, -1, 1), which the vehicle
multiplies by the action scale (`max_speed_cmd_mps`: 3 m/s, 2 m/s for the `gpu` preset; in the metadata) to get its velocity command (world frame, or the
heading frame for `EnvConfig.obs_frame == "heading"`: `action_meaning` says which). B is symbolic;
there is no sampling and no PRNG in the graph. The graph is built from the saved weights with
onnx's helper API (MatMul, Add, LeakyRelu(0.01) after each hidden layer, Clip; for the conv
LiDAR encoder, `PPOConfig.lidar_encoder="conv"`, first Slice the ranges out of `obs`, Unsqueeze
them to [B, 1, num_beams], run Conv + LeakyRelu per layer to [B, channels, positions], Transpose
and Flatten to the position-major features of `mjxnav.learn.networks`, and Concat them between the
observation's parts before and after the ranges; for the min-pool encoder, "minpool", Slice the
ranges, Pad them with their last range to whole sectors, Reshape to [B, sectors, pool_beams],
ReduceMin over the beams and Concat likewise; for "convpool" both branches on the same slice,
the minima first), and its metadata (`metadata_props`) holds the observation layout
(`ObservationLayout.describe()`), the frame of the goal offset, velocity and action
(`obs_frame`: "world" or "heading"), the action scale (m/s), the control period (s), the
LiDAR velocity limiter the policy was trained with (`collision_prevention`, JSON of
`EnvConfig.collision_prevention`; `mjxnav.sim.safety`, off when its dist_m < 0), the LiDAR
encoder ("mlp", "conv", "minpool" or "convpool") with policy.json's `network` entry, and the
mjxnav version, as strings (JSON for the layout and the network).

`NumpyPolicy` runs the same actor from `policy.npz` with NumPy alone (what a robot without
JAX or onnxruntime runs); a conv actor also reads the strides and the ranges' slice from the
`network.conv` entry of the policy.json beside it, a min-pool actor (which has no arrays of its
own) the sector width and the slice from `network.minpool`, a convpool actor the conv's entry
and the sector width of `network.minpool`. Both are tested against the JAX policy
(`tests/test_export.py`).

onnx and onnxruntime come with the `export` extra: `pip install -e ".[export]"`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mjxnav.deploy.export import ExportError, export
from mjxnav.learn.checkpoint import (
    CheckpointError,
    load_policy,
)


def _parse(argv):
    p = argparse.ArgumentParser(prog="python -m mjxnav.export",
                                description="Write a policy's deterministic actor as ONNX.")
    p.add_argument("--policy", required=True, help="run directory, policy.json/policy.npz or checkpoint")
    p.add_argument("--out", default=None,
                   help="ONNX file to write (default: policy.onnx beside the policy)")
    return p.parse_args(argv)


def main(argv=None) -> int:
    try:
        args = _parse(argv)
    except SystemExit as e:  # argparse's own usage errors
        return int(e.code or 0)
    try:
        import onnx  # noqa: F401
    except ImportError:
        print('error: exporting needs onnx: pip install -e ".[export]"', file=sys.stderr)
        return 2
    source = Path(args.policy)
    out = Path(args.out) if args.out else (source if source.is_dir() else source.parent) / "policy.onnx"
    try:
        policy = load_policy(source)
        if policy.note:
            print(policy.note, file=sys.stderr)
        export(policy, out)
    except (CheckpointError, ExportError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0
