"""The deterministic policy as an ONNX graph, and a NumPy runner of the same policy.

`python -m mjxnav.export --policy RUN_DIR [--out policy.onnx]` writes the actor's mean as one
ONNX graph: input `obs` [B, observation_size] float32 (423 values, the layout of
`mjxnav.observation`), output `action` [B, 2] float32 = clip(actor mean, -1, 1), which the vehicle
multiplies by the action scale (3 m/s) to get its velocity command (world frame, or the
heading frame for `EnvConfig.obs_frame == "heading"`: `action_meaning` says which). B is symbolic;
there is no sampling and no PRNG in the graph. The graph is built from the saved weights with
onnx's helper API (MatMul, Add, LeakyRelu(0.01) after each hidden layer, Clip), and its
metadata (`metadata_props`) holds the observation layout (`ObservationLayout.describe()`), the
frame of the goal offset, velocity and action (`obs_frame`: "world" or "heading"), the action
scale (m/s), the control period (s) and the mjxnav version, as strings (JSON for the layout).

`NumpyPolicy` runs the same actor from `policy.npz` with NumPy alone (what a robot without
JAX or onnxruntime runs). Both are tested against the JAX policy (`tests/test_export.py`).

onnx and onnxruntime come with the `export` extra: `pip install -e ".[export]"`.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from mjxnav import __version__, observation
from mjxnav.checkpoint import CheckpointError, Policy, atomic_write, load_policy, probe_writable

OPSET = 17
"""ONNX opset of the exported graph (onnxruntime has run it since 1.11)."""

LEAKY_SLOPE = 0.01
"""flax's nn.leaky_relu default negative slope, which the actor uses after each hidden layer."""

INPUT_NAME = "obs"
OUTPUT_NAME = "action"


class ExportError(ValueError):
    """A policy that cannot be exported, or an output that cannot be written."""


def _dense_layers(params_actor) -> list[tuple[np.ndarray, np.ndarray]]:
    """(kernel (in, out), bias (out,)) of each actor layer, input first, as float32."""
    layers = params_actor["params"]["MLP_0"]
    return [(np.asarray(layers[f"Dense_{i}"]["kernel"], np.float32),
             np.asarray(layers[f"Dense_{i}"]["bias"], np.float32)) for i in range(len(layers))]


def observation_layout(env_config) -> dict:
    """Where each part of the observation lies ([start, stop) indices) and how it is scaled:
    `mjxnav.observation.layout(env_config).describe()`."""
    return observation.layout(env_config).describe()


def metadata(policy: Policy) -> dict[str, str]:
    """The graph's metadata_props: every value a string."""
    env = policy.env_config
    obs_layout = observation.layout(env)
    return {
        "observation_layout": json.dumps(observation_layout(env)),
        "obs_frame": obs_layout.frame,
        "action_scale_mps": repr(float(env.max_speed_cmd_mps)),
        "action_meaning": obs_layout.action_meaning(scale="action_scale_mps"),
        "control_period_s": repr(float(env.control_period_s)),
        "mjxnav_version": __version__,
        "source_policy": policy.source,
    }


def to_onnx(policy: Policy):
    """The deterministic actor of `policy` as an `onnx.ModelProto` (see the module docstring)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    layers = _dense_layers(policy.params.actor)
    obs_size = policy.env_config.observation_size
    if layers[0][0].shape[0] != obs_size:
        raise ExportError(f"the actor reads {layers[0][0].shape[0]} values but the policy's "
                          f"observation has {obs_size}")
    initializers, nodes = [], []
    x = INPUT_NAME
    for i, (kernel, bias) in enumerate(layers):
        initializers += [numpy_helper.from_array(kernel, f"dense{i}_kernel"),
                         numpy_helper.from_array(bias, f"dense{i}_bias")]
        nodes += [helper.make_node("MatMul", [x, f"dense{i}_kernel"], [f"dense{i}_matmul"]),
                  helper.make_node("Add", [f"dense{i}_matmul", f"dense{i}_bias"], [f"dense{i}"])]
        x = f"dense{i}"
        if i < len(layers) - 1:
            nodes.append(helper.make_node("LeakyRelu", [x], [f"hidden{i}"], alpha=LEAKY_SLOPE))
            x = f"hidden{i}"
    initializers += [numpy_helper.from_array(np.array(-1.0, np.float32), "action_min"),
                     numpy_helper.from_array(np.array(1.0, np.float32), "action_max")]
    nodes.append(helper.make_node("Clip", [x, "action_min", "action_max"], [OUTPUT_NAME]))
    graph = helper.make_graph(
        nodes, "mjxnav_policy",
        [helper.make_tensor_value_info(INPUT_NAME, TensorProto.FLOAT, ["batch", obs_size])],
        [helper.make_tensor_value_info(OUTPUT_NAME, TensorProto.FLOAT,
                                       ["batch", layers[-1][0].shape[1]])],
        initializers)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)],
                              producer_name="mjxnav", producer_version=__version__)
    model.ir_version = 8  # the newest that onnxruntime releases since 1.11 read
    helper.set_model_props(model, metadata(policy))
    onnx.checker.check_model(model, full_check=True)
    return model


def onnx_session(path: str | Path, threads: int = 1):
    """An onnxruntime InferenceSession of an exported policy on the CPU with `threads` threads
    (one core by default: a robot's companion computer runs other work beside it)."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


class NumpyPolicy:
    """The deterministic actor run with NumPy alone, from `policy.npz`'s `actor/...` arrays."""

    def __init__(self, layers: list[tuple[np.ndarray, np.ndarray]]):
        self.layers = [(np.ascontiguousarray(k, np.float32), np.asarray(b, np.float32))
                       for k, b in layers]

    @classmethod
    def from_policy(cls, policy: Policy) -> NumpyPolicy:
        return cls(_dense_layers(policy.params.actor))

    @classmethod
    def from_npz(cls, path: str | Path) -> NumpyPolicy:
        """From a policy.npz alone (no JAX, no flax)."""
        with np.load(path, allow_pickle=False) as z:
            count = len([k for k in z.files if k.startswith("actor/MLP_0/") and k.endswith("/kernel")])
            return cls([(z[f"actor/MLP_0/Dense_{i}/kernel"], z[f"actor/MLP_0/Dense_{i}/bias"])
                        for i in range(count)])

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Actions (..., 2) in [-1, 1] for observations (..., observation_size)."""
        x = np.asarray(obs, np.float32)
        for i, (kernel, bias) in enumerate(self.layers):
            x = x @ kernel + bias
            if i < len(self.layers) - 1:
                x = np.where(x > 0, x, np.float32(LEAKY_SLOPE) * x)
        return np.clip(x, -1.0, 1.0)


def export(policy: Policy, out: str | Path) -> Path:
    """Write the ONNX graph of a loaded policy to `out` atomically (the output is checked
    first, so an unwritable one fails before any work); return the path."""
    out = Path(out)
    _check_writable(out)
    atomic_write(out, to_onnx(policy).SerializeToString())
    return out


def _check_writable(out: Path) -> None:
    """An unwritable output (or one that names a folder) fails before the export."""
    if out.is_dir():
        raise ExportError(f"--out {out} is a folder: name the .onnx file to write")
    try:
        probe_writable(out.parent)
    except OSError as e:
        raise OSError(f"cannot write {out}: {e.strerror or e}") from None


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


if __name__ == "__main__":
    sys.exit(main())
