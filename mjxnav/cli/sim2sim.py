"""Sim-to-sim: the exported policy flown by C MuJoCo, checked against the MJX evaluation.

`python -m mjxnav.sim2sim --policy RUN_DIR --out DIR` flies the policy's ONNX graph
(`mjxnav.export`, run by onnxruntime, or `--runtime numpy`) in every scenario twice, on the
same held-out layouts (`mjxnav.evaluate.scenario_layouts`):

- **C MuJoCo**: each layout's scene is its `arena.to_mjcf` export, compiled by
  `mujoco.MjModel.from_xml_string` and stepped by `mujoco.mj_step` at the scene's 1 ms; the
  LiDAR is `mujoco.mj_multiRay` on that scene (all beams in one call, obstacle geom group only,
  the vehicle's body excluded), an implementation independent of `mjxnav.sim.lidar`; collisions
  are read from the compiled scene's geoms (`SceneObstacles`), not from the Layout. The
  controller is the cascade of `mjxnav.sim.control` (velocity 50 Hz, attitude 250 Hz, rate 1 kHz)
  in NumPy (`mjxnav.deploy.control_numpy`), batched over the trials. No JAX runs in the loop (it only
  draws the layouts and the controller gains beforehand). Observations and commands are
  built as `NavEnv` builds them, through the same `mjxnav.task.observation` layout, in the policy's
  `EnvConfig.obs_frame` (the "heading" frame's rotations by the vehicle's yaw included). The
  episode rules are `mjxnav.task.env`'s: a collision (footprint touching an obstacle, leaving the
  flight region or the altitude band) ends a trial, and a trial that lasts `episode_steps`
  steps succeeds if it ends inside the goal radius.
- **MJX**: `mjxnav.evaluate.run_trials` of the JAX policy in `NavEnv` with the `mjx` backend
  (`--mjx-backend rigid` for the hand-written one).

Table 3's layouts (env1..env4) are fixed and the policy is deterministic, so their start
positions are jittered by +-`--table3-jitter-m` (0.2 m) for distinct trials; the other
scenarios draw fresh layouts per trial. Per scenario the results give both success rates with
95 % Wilson intervals, collision and timeout rates, the paired trials whose outcome differs,
how far apart the vehicle ends in the two engines (median and maximum over the trials), and
whether the two rates agree (each lies inside the other's 95 % interval). It also measures
the policy's inference latency per action (batch 1) on one CPU core, onnxruntime and NumPy, in
a child process pinned to that core with one thread.

Writes DIR/results.json, DIR/results.md and DIR/policy.onnx (and, for a policy read from a
checkpoint, DIR/policy.npz and DIR/policy.json, the files the NumPy latency reads).
`onnxruntime` comes with the `export` extra.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from pathlib import Path

from mjxnav.cli.evaluate import parse_scenarios
from mjxnav.config import TrainConfig
from mjxnav.deploy.export import ExportError, NumpyPolicy, export, onnx_session
from mjxnav.deploy.sim2sim import (
    DEFAULT_SCENARIOS,
    TABLE3_JITTER_M,
    compare,
    latency_on_one_core,
    results_markdown,
)
from mjxnav.learn.checkpoint import (
    POLICY_ARRAYS,
    CheckpointError,
    atomic_write,
    atomic_write_json,
    device_info,
    load_policy,
    save_policy,
    versions,
)

# ------------------------------------------------------------------------------------ CLI


def _parse(argv):
    p = argparse.ArgumentParser(prog="python -m mjxnav.sim2sim",
                                description="Fly the exported policy in C MuJoCo and compare "
                                "with the MJX evaluation.")
    p.add_argument("--policy", required=True, help="run directory, policy.json/policy.npz or checkpoint")
    p.add_argument("--out", default=None, help="output folder (default: RUN_DIR/sim2sim)")
    p.add_argument("--scenarios", default=",".join(DEFAULT_SCENARIOS),
                   help="comma-separated scenario names")
    p.add_argument("--trials", type=int, default=100, help="trials per scenario (default 100)")
    p.add_argument("--seed", type=int, default=0, help="seed of the evaluation layouts")
    p.add_argument("--table3-jitter-m", type=float, default=TABLE3_JITTER_M,
                   help="start jitter of the fixed env1..env4 layouts, +- m (default 0.2)")
    p.add_argument("--runtime", choices=("onnxruntime", "numpy"), default="onnxruntime",
                   help="what runs the policy in the C MuJoCo loop")
    p.add_argument("--mjx-backend", choices=("mjx", "rigid"), default="mjx",
                   help="physics backend of the JAX evaluation (default mjx)")
    p.add_argument("--latency-repeats", type=int, default=5000,
                   help="timed inferences per runtime (0: skip the latency measurement)")
    args = p.parse_args(argv)
    scenarios = parse_scenarios(args.scenarios)
    if args.trials < 1:
        raise ValueError(f"--trials must be >= 1 (got {args.trials})")
    if not (0 <= args.table3_jitter_m < 1):
        raise ValueError(f"--table3-jitter-m must be in [0, 1) m (got {args.table3_jitter_m})")
    if args.latency_repeats < 0:
        raise ValueError(f"--latency-repeats must be >= 0 (got {args.latency_repeats})")
    return args, scenarios


def main(argv=None) -> int:
    try:
        args, scenarios = _parse(argv)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except SystemExit as e:
        return int(e.code or 0)
    have_onnx = all(importlib.util.find_spec(m) is not None for m in ("onnx", "onnxruntime"))
    if args.runtime == "onnxruntime" and not have_onnx:
        print('error: --runtime onnxruntime needs onnx and onnxruntime: pip install -e ".[export]" '
              "(or --runtime numpy)", file=sys.stderr)
        return 2
    try:
        policy = load_policy(args.policy)
        if policy.note:
            print(policy.note, file=sys.stderr)
        source = Path(args.policy)
        out = Path(args.out) if args.out else (source if source.is_dir() else source.parent) / "sim2sim"
        # The ONNX graph is flown (onnxruntime) or only timed beside NumPy, when onnx is there.
        onnx_path = export(policy, out / "policy.onnx") if have_onnx else None
        npz_path = Path(policy.source)
        if npz_path.name != POLICY_ARRAYS:  # a checkpoint: the latency child reads policy files
            npz_path = save_policy(out, policy.params, TrainConfig(env=policy.env_config,
                                                                   ppo=policy.ppo_config))
    except (CheckpointError, ExportError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.runtime == "onnxruntime":
        session = onnx_session(onnx_path, threads=1)
        act = lambda obs: session.run(None, {"obs": obs})[0]  # noqa: E731
    else:
        act = NumpyPolicy.from_policy(policy)
    start = time.perf_counter()
    summaries = compare(policy, act, scenarios, args.trials, args.seed, args.table3_jitter_m,
                        args.mjx_backend, log=lambda s: print(s, file=sys.stderr))
    latency = (latency_on_one_core(onnx_path, npz_path, args.latency_repeats)
               if args.latency_repeats else None)
    doc = {"scenarios": summaries, "policy": policy.source, "runtime": args.runtime,
           "mjx_backend": args.mjx_backend, "trials": args.trials, "seed": args.seed,
           "table3_jitter_m": args.table3_jitter_m, "latency_per_action": latency,
           "wall_s": time.perf_counter() - start, "versions": versions(), "device": device_info(),
           "command": "python -m mjxnav.sim2sim " + " ".join(argv if argv is not None else sys.argv[1:])}
    md = results_markdown(doc)
    try:
        atomic_write_json(out / "results.json", doc)
        atomic_write(out / "results.md", (md + "\n").encode())
    except OSError as e:
        print(f"error: cannot write the results to {out}: {e.strerror or e}", file=sys.stderr)
        return 2
    print(md)
    print(f"wrote {out / 'results.json'}")
    return 0
