"""The deterministic policy as an ONNX graph (`to_onnx`, `export`), and a NumPy runner of the
same policy (`NumpyPolicy`), both built from the saved weights.

The graph's input, output and metadata, and the command line `python -m mjxnav.export`, are
described in `mjxnav.cli.export`; `tests/test_export.py` holds both runners to the JAX policy
within 1e-5.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from mjxnav import __version__
from mjxnav.config import conv_output_length, pool_sectors, to_dict
from mjxnav.io_safe import UnsafeOutput, check_output
from mjxnav.learn.checkpoint import (
    POLICY_JSON,
    atomic_write,
    network_doc,
    probe_writable,
)
from mjxnav.learn.networks import ConvPoolEncoder, Policy, PoolEncoder
from mjxnav.task import observation

OPSET = 17
"""ONNX opset of the exported graph (onnxruntime has run it since 1.11)."""

LEAKY_SLOPE = 0.01
"""flax's nn.leaky_relu default negative slope, which the actor uses after each hidden layer."""

INPUT_NAME = "obs"
OUTPUT_NAME = "action"


class ExportError(ValueError):
    """A policy that cannot be exported, or an output that cannot be written."""


@dataclasses.dataclass(frozen=True)
class ActorWeights:
    """The deterministic actor as float32 NumPy arrays, what the ONNX graph and `NumpyPolicy`
    run: an optional min-pool and/or conv stack over obs[lidar[0]:lidar[1]] (with both, the
    sector minima come first), then the dense layers."""

    dense: list[tuple[np.ndarray, np.ndarray]]
    """(kernel (in, out), bias (out,)) of each dense layer, input first."""
    conv: list[tuple[np.ndarray, np.ndarray, int]] = dataclasses.field(default_factory=list)
    """(kernel (width, in, out), bias (out,), stride) of each conv layer; empty for an MLP."""
    lidar: tuple[int, int] | None = None
    """[start, stop) of the ranges the convolution or the min-pool reads; None for an MLP."""
    pool_beams: int | None = None
    """Beams per sector of a min-pool or convpool actor (`mjxnav.learn.networks.sector_min`); None
    otherwise."""

    def mlp_input_size(self, obs_size: int) -> int:
        """What the first dense layer must read for observations of `obs_size` values."""
        if self.lidar is None:
            return obs_size
        start, stop = self.lidar
        size = obs_size - (stop - start)
        if self.pool_beams is not None:
            size += pool_sectors(stop - start, self.pool_beams)
        if self.conv:
            positions = conv_output_length(stop - start, tuple(k.shape[0] for k, _, _ in self.conv),
                                           tuple(s for _, _, s in self.conv))
            size += positions * self.conv[-1][0].shape[2]
        return size


def _actor_weights(params_actor, lidar: tuple[int, int] | None = None,
                   strides: tuple[int, ...] | None = None) -> ActorWeights:
    """The `ActorWeights` of flax actor variables; a conv actor (a "LidarConv_0" entry) needs
    the ranges' slice and its strides, which the arrays do not hold."""
    tree = params_actor["params"]

    def pairs(layers, name):
        return [(np.asarray(layers[f"{name}_{i}"]["kernel"], np.float32),
                 np.asarray(layers[f"{name}_{i}"]["bias"], np.float32)) for i in range(len(layers))]

    dense = pairs(tree["MLP_0"], "Dense")
    if "LidarConv_0" not in tree:
        if lidar is not None:
            raise ExportError("the policy's config has a conv LiDAR encoder but its actor has "
                              "no conv layers (LidarConv_0)")
        return ActorWeights(dense)
    conv = pairs(tree["LidarConv_0"], "Conv")
    if lidar is None or strides is None or len(strides) != len(conv):
        raise ExportError(f"the actor has {len(conv)} LiDAR conv layers but no matching strides "
                          f"and LiDAR slice to run them (got strides {strides}, slice {lidar})")
    return ActorWeights(dense, [(k, b, int(s)) for (k, b), s in zip(conv, strides)],
                        (int(lidar[0]), int(lidar[1])))


def _pool_weights(params_actor, lidar: tuple[int, int], pool_beams: int,
                  strides: tuple[int, ...] | None = None) -> ActorWeights:
    """The `ActorWeights` of a min-pool actor's flax variables (dense layers only), or with
    `strides` a convpool actor's (its conv layers too)."""
    weights = (_actor_weights(params_actor) if strides is None
               else _actor_weights(params_actor, lidar, strides))
    return dataclasses.replace(weights, lidar=(int(lidar[0]), int(lidar[1])),
                               pool_beams=int(pool_beams))


def _policy_weights(policy: Policy) -> ActorWeights:
    encoder = policy.networks.actor.encoder
    if encoder is None:
        return _actor_weights(policy.params.actor)
    if isinstance(encoder, PoolEncoder):
        return _pool_weights(policy.params.actor, encoder.lidar, encoder.beams)
    if isinstance(encoder, ConvPoolEncoder):
        return _pool_weights(policy.params.actor, encoder.lidar, encoder.beams, encoder.strides)
    return _actor_weights(policy.params.actor, encoder.lidar, encoder.strides)


def observation_layout(env_config) -> dict:
    """Where each part of the observation lies ([start, stop) indices) and how it is scaled:
    `mjxnav.task.observation.layout(env_config).describe()`."""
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
        # The velocity limiter the policy was trained with (mjxnav.sim.safety; dist_m < 0: none):
        # the flight stack applies it to the command (PX4: CP_DIST with the LiDAR as its sensor).
        "collision_prevention": json.dumps(to_dict(env.collision_prevention)),
        "lidar_encoder": policy.ppo_config.lidar_encoder,
        "network": json.dumps(network_doc(policy.ppo_config, obs_layout)),
        "mjxnav_version": __version__,
        "source_policy": policy.source,
    }


def to_onnx(policy: Policy):
    """The deterministic actor of `policy` as an `onnx.ModelProto` (see the module docstring)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    weights = _policy_weights(policy)
    layers = weights.dense
    obs_size = observation.layout(policy.env_config).size
    if layers[0][0].shape[0] != weights.mlp_input_size(obs_size):
        raise ExportError(f"the actor's MLP reads {layers[0][0].shape[0]} values but the policy's "
                          f"observation gives it {weights.mlp_input_size(obs_size)}")
    initializers, nodes = [], []
    x = INPUT_NAME
    if weights.conv or weights.pool_beams is not None:
        x = _encoder_nodes(weights, obs_size, initializers, nodes)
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


def _encoder_nodes(weights: ActorWeights, obs_size: int, initializers: list, nodes: list) -> str:
    """Append the min-pool and/or conv encoder's nodes (module docstring) reading `obs`; return
    the name of the MLP's input [B, mlp_input_size]."""
    from onnx import helper, numpy_helper

    def constant(name, values):
        initializers.append(numpy_helper.from_array(np.asarray(values, np.int64), name))
        return name

    def obs_slice(name, start, stop):
        nodes.append(helper.make_node(
            "Slice", [INPUT_NAME, constant(f"{name}_starts", [start]),
                      constant(f"{name}_ends", [stop]), constant(f"{name}_axes", [1])], [name]))
        return name

    start, stop = weights.lidar
    ranges = obs_slice("lidar", start, stop)
    pooled = weights.pool_beams is not None
    features = [_pool_nodes(weights, ranges, constant, nodes)] if pooled else []
    features += [_conv_nodes(weights, ranges, initializers, nodes)] if weights.conv else []
    parts = ([obs_slice("obs_before_lidar", 0, start)] if start > 0 else []) + features
    parts += [obs_slice("obs_after_lidar", stop, obs_size)] if stop < obs_size else []
    nodes.append(helper.make_node("Concat", parts, ["mlp_input"], axis=1))
    return "mlp_input"


def _pool_nodes(weights: ActorWeights, ranges: str, constant, nodes: list) -> str:
    """Append the min-pool of `ranges` [B, num_beams]; return the name of its [B, sectors]."""
    from onnx import helper

    beams = weights.lidar[1] - weights.lidar[0]
    sectors = pool_sectors(beams, weights.pool_beams)
    x = ranges
    if sectors * weights.pool_beams > beams:  # pad the last sector with its own last range
        nodes.append(helper.make_node(
            "Pad", [x, constant("pool_pads", [0, 0, 0, sectors * weights.pool_beams - beams])],
            ["pool_padded"], mode="edge"))
        x = "pool_padded"
    nodes += [helper.make_node("Reshape", [x, constant("pool_shape", [0, sectors, weights.pool_beams])],
                               ["pool_sectors"]),
              helper.make_node("ReduceMin", ["pool_sectors"], ["pool_features"], axes=[2], keepdims=0)]
    return "pool_features"


def _conv_nodes(weights: ActorWeights, ranges: str, initializers: list, nodes: list) -> str:
    """Append the conv stack on `ranges` [B, num_beams]; return the name of its flattened
    position-major features."""
    from onnx import helper, numpy_helper

    initializers.append(numpy_helper.from_array(np.asarray([1], np.int64), "channel_axis"))
    nodes.append(helper.make_node("Unsqueeze", [ranges, "channel_axis"], ["conv_input"]))
    x = "conv_input"  # [B, 1, num_beams]
    for j, (kernel, bias, stride) in enumerate(weights.conv):
        # flax's kernel is (width, in, out); ONNX's is (out, in, width).
        initializers += [numpy_helper.from_array(np.ascontiguousarray(kernel.transpose(2, 1, 0)),
                                                 f"conv{j}_kernel"),
                         numpy_helper.from_array(bias, f"conv{j}_bias")]
        nodes += [helper.make_node("Conv", [x, f"conv{j}_kernel", f"conv{j}_bias"], [f"conv{j}"],
                                   kernel_shape=[kernel.shape[0]], strides=[stride], pads=[0, 0]),
                  helper.make_node("LeakyRelu", [f"conv{j}"], [f"conv{j}_act"], alpha=LEAKY_SLOPE)]
        x = f"conv{j}_act"  # [B, channels, positions]
    nodes += [helper.make_node("Transpose", [x], ["conv_positions"], perm=[0, 2, 1]),
              helper.make_node("Flatten", ["conv_positions"], ["conv_features"], axis=1)]
    return "conv_features"


def _numpy_conv1d(x: np.ndarray, kernel: np.ndarray, bias: np.ndarray, stride: int) -> np.ndarray:
    """VALID 1-D convolution (cross-correlation, as flax and ONNX): x (..., L, in), kernel
    (width, in, out) -> (..., (L - width) // stride + 1, out)."""
    windows = np.lib.stride_tricks.sliding_window_view(x, kernel.shape[0], axis=-2)[..., ::stride, :, :]
    return np.einsum("...pck,kco->...po", windows, kernel, optimize=True) + bias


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

    def __init__(self, weights: ActorWeights):
        self.layers = [(np.ascontiguousarray(k, np.float32), np.asarray(b, np.float32))
                       for k, b in weights.dense]
        self.conv = [(np.asarray(k, np.float32), np.asarray(b, np.float32), s)
                     for k, b, s in weights.conv]
        self.lidar = weights.lidar
        self.pool_beams = weights.pool_beams

    @classmethod
    def from_policy(cls, policy: Policy) -> NumpyPolicy:
        return cls(_policy_weights(policy))

    @classmethod
    def from_npz(cls, path: str | Path) -> NumpyPolicy:
        """From a policy.npz (no JAX, no flax); a conv actor's strides and LiDAR slice come from
        the `network.conv` entry of the policy.json beside it, a min-pool actor's sector width
        and slice from its `network.minpool`, a convpool actor's from both: the strides and
        slice from `network.conv`, the sector width from `network.minpool` (a policy.npz
        without a policy.json beside it is read as an MLP's; a conv actor's is refused)."""
        path = Path(path)
        with np.load(path, allow_pickle=False) as z:
            tree: dict = {}
            for key in z.files:
                if key.startswith("actor/"):
                    *names, leaf = key.split("/")[1:]
                    node = tree
                    for name in names:
                        node = node.setdefault(name, {})
                    node[leaf] = z[key]
        if "MLP_0" not in tree:
            raise ExportError(f"{path} holds no actor/MLP_0 arrays: not a policy.npz (a "
                              "checkpoint is read with mjxnav.learn.checkpoint.load_policy)")
        json_path = path.with_name(POLICY_JSON)
        if "LidarConv_0" not in tree:
            if not json_path.exists():
                return cls(_actor_weights({"params": tree}))
            try:
                network = json.loads(json_path.read_text())["network"]
                encoder = network.get("lidar_encoder", "mlp")
                if encoder in ("conv", "convpool"):
                    raise ExportError(f'{json_path} says lidar_encoder="{encoder}" but {path} '
                                      "holds no conv layers (actor/LidarConv_0): not its policy.npz")
                if encoder != "minpool":
                    return cls(_actor_weights({"params": tree}))
                pool = network["minpool"]
                lidar, beams = tuple(pool["lidar_slice"]), int(pool["pool_beams"])
            except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
                raise ExportError(f"cannot read the network entry of {json_path}, which says how "
                                  f"to run {path} ({type(e).__name__}: {e})") from None
            return cls(_pool_weights({"params": tree}, lidar, beams))
        try:
            network = json.loads(json_path.read_text())["network"]
            conv = network["conv"]
            lidar, strides = tuple(conv["lidar_slice"]), tuple(conv["strides"])
            beams = None
            if network.get("lidar_encoder") == "convpool":
                pool = network["minpool"]
                beams = int(pool["pool_beams"])
                if tuple(pool["lidar_slice"]) != lidar or beams < 1:
                    raise ValueError(f"network.minpool (slice {pool['lidar_slice']}, pool_beams "
                                     f"{beams}) must read the conv's slice {list(lidar)} in "
                                     "sectors of >= 1 beam")
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
            raise ExportError(f"{path} holds a conv LiDAR encoder, whose strides and LiDAR slice "
                              f"are in {json_path}'s network.conv (and a convpool one's sector "
                              f"width in network.minpool): cannot read it "
                              f"({type(e).__name__}: {e})") from None
        if beams is not None:
            return cls(_pool_weights({"params": tree}, lidar, beams, strides))
        return cls(_actor_weights({"params": tree}, lidar, strides))

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Actions (..., 2) in [-1, 1] for observations (..., observation_size)."""
        x = np.asarray(obs, np.float32)
        if self.lidar is not None:
            start, stop = self.lidar
            ranges = x[..., start:stop]
            features = []
            if self.pool_beams is not None:
                features.append(observation.sector_minima(ranges, self.pool_beams, np))
            if self.conv:
                y = ranges[..., None]  # (..., num_beams, 1)
                for kernel, bias, stride in self.conv:
                    y = _numpy_conv1d(y, kernel, bias, stride)
                    y = np.where(y > 0, y, np.float32(LEAKY_SLOPE) * y)
                features.append(y.reshape(*y.shape[:-2], -1))  # position-major, as the flax actor
            x = np.concatenate([x[..., :start], *features, x[..., stop:]], axis=-1)
        if x.shape[-1] != self.layers[0][0].shape[0]:
            raise ExportError(f"the actor's first layer reads {self.layers[0][0].shape[0]} values "
                              f"but the observation has {np.shape(obs)[-1]} (a conv, min-pool or "
                              "convpool actor's policy.npz needs the policy.json written beside it)")
        for i, (kernel, bias) in enumerate(self.layers):
            x = x @ kernel + bias
            if i < len(self.layers) - 1:
                x = np.where(x > 0, x, np.float32(LEAKY_SLOPE) * x)
        return np.clip(x, -1.0, 1.0)


def export(policy: Policy, out: str | Path) -> Path:
    """Write the ONNX graph of a loaded policy to `out` atomically (the output is checked
    first, so an unwritable one fails before any work); return the path. `out` must end in
    .onnx and may replace only an ONNX file that mjxnav wrote (`written_by_export`): never a
    policy, a link or a special file."""
    out = Path(out)
    _check_writable(out)
    atomic_write(out, to_onnx(policy).SerializeToString(), may_replace=written_by_export)
    return out


def written_by_export(path: Path) -> bool:
    """Whether `path` holds an ONNX model whose producer is mjxnav (an earlier export)."""
    import onnx

    try:
        model = onnx.load_model_from_string(Path(path).read_bytes())
    except Exception:  # noqa: BLE001 - protobuf raises its own DecodeError; any failure: not ours
        return False
    return model.producer_name == "mjxnav"


def _check_writable(out: Path) -> None:
    """An output that is not an .onnx file, would replace a file export did not write, or is
    unwritable fails before the export."""
    if out.is_dir() and not out.is_symlink():
        raise ExportError(f"--out {out} is a folder: name the .onnx file to write")
    if out.suffix != ".onnx":
        raise ExportError(f"--out must name a .onnx file (got {str(out)!r})")
    try:
        check_output(out, may_replace=written_by_export)
    except UnsafeOutput as e:
        raise ExportError(f"--out {e}") from None
    try:
        probe_writable(out.parent)
    except OSError as e:
        raise OSError(f"cannot write {out}: {e.strerror or e}") from None
