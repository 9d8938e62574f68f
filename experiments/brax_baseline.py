"""brax's own PPO, with MuJoCo Playground's locomotion settings, on mjxnav's `NavEnv`.

    python -m experiments.brax_baseline --backend rigid --steps 200000000 --trials 1000 --out DIR

The baseline of the learning issue: what a user gets by handing `NavEnv` (the `gpu` preset's
environment: random layouts, the path-distance shaping, R_clear and the 5 m goal scale; brax's
value network reads the policy's observation, as it has no privileged critic) to
`brax.training.agents.ppo.train` with the settings MuJoCo Playground tunes for its locomotion tasks
(`mujoco_playground/config/locomotion_params.py`, `brax_ppo_config`, `PLAYGROUND` below):
8192 envs, unroll 20, 32 minibatches of 256 sequences, 4 updates per batch, discount 0.97,
lr 3e-4, entropy 1e-2, gradient clip 1, normalized observations, a 128x4 policy and a 256x5
value network (brax's default swish activation, tanh-normal actions).

`NavEnv` resets itself (fresh layout per episode), so brax runs with the documented wrap
(`mjxnav.brax_training_wrap`: vmap, plus the episode figures brax's rollout reads) and without
brax's EpisodeWrapper / AutoResetWrapper, which would replay one layout. brax's own
evaluator is off; instead, at each of brax's `--evals` points its deterministic policy (tanh
of the mean) flies the same held-out layouts as every mjxnav variant, through
`mjxnav.evaluate.run_trials` (the `eval_seed` stream of the `gpu` preset). Writes
DIR/results.json (settings, curve, final summary, timing, versions, device) and
DIR/results.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import sys
import time
from pathlib import Path
from typing import Any

PLAYGROUND = {
    "num_envs": 8192,
    "unroll_length": 20,
    "batch_size": 256,
    "num_minibatches": 32,
    "num_updates_per_batch": 4,
    "discounting": 0.97,
    "learning_rate": 3e-4,
    "entropy_cost": 1e-2,
    "max_grad_norm": 1.0,
    "normalize_observations": True,
    "reward_scaling": 1.0,
    "policy_hidden_layer_sizes": (128, 128, 128, 128),
    "value_hidden_layer_sizes": (256, 256, 256, 256, 256),
}
"""MuJoCo Playground's `locomotion_params.brax_ppo_config` (the defaults of every locomotion
task before per-task edits); num_timesteps and num_evals are set by this script's arguments."""


@dataclasses.dataclass(frozen=True)
class BraxActor:
    """A brax PPO policy as an `mjxnav.evaluate.Actor`: params are brax's (normalizer, policy,
    value) tuple, `make_policy` brax's `make_inference_fn(networks)` (one function per run, so
    the compiled rollout is reused at every evaluation)."""

    make_policy: Any

    def init(self, params, layouts, obs):
        return ()

    def act(self, params, carry, obs, info, key):
        action, _ = self.make_policy(params, deterministic=True)(obs, key)
        return action, carry


def parse_args(argv):
    p = argparse.ArgumentParser(prog="python -m experiments.brax_baseline",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--backend", default="rigid", choices=("rigid", "mjx"))
    p.add_argument("--steps", type=float, default=2e8, help="env steps (default 2e8, the paper's budget)")
    p.add_argument("--evals", type=int, default=11, help="held-out evaluations, the first before training")
    p.add_argument("--trials", type=int, default=1000, help="held-out random layouts per evaluation")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--num-envs", type=int, default=PLAYGROUND["num_envs"],
                   help="override Playground's 8192 (e.g. for a CPU smoke run)")
    p.add_argument("--batch-size", type=int, default=PLAYGROUND["batch_size"])
    p.add_argument("--num-minibatches", type=int, default=PLAYGROUND["num_minibatches"])
    p.add_argument("--out", required=True)
    return p.parse_args(argv)


def main(argv=None) -> int:
    import jax
    from brax.training.agents.ppo import networks as brax_networks
    from brax.training.agents.ppo import train as brax_ppo

    from benchmarks.brax_compat import device_put_replicated_shim
    from mjxnav import evaluation
    from mjxnav.config import ConfigError, preset, validate
    from mjxnav.deploy import brax_training
    from mjxnav.learn import loop
    from mjxnav.learn.checkpoint import (
        atomic_write,
        atomic_write_json,
        device_info,
        jsonable,
        versions,
    )
    from mjxnav.task.env import NavEnv

    args = parse_args(sys.argv[1:] if argv is None else argv)
    settings = dict(PLAYGROUND, num_envs=args.num_envs, batch_size=args.batch_size,
                    num_minibatches=args.num_minibatches)
    steps = int(args.steps)
    per_update = settings["batch_size"] * settings["num_minibatches"] * settings["unroll_length"]
    try:
        for flag, value in (("--seed", args.seed), ("--trials", args.trials),
                            ("--num-envs", args.num_envs), ("--batch-size", args.batch_size),
                            ("--num-minibatches", args.num_minibatches)):
            if not (0 if flag == "--seed" else 1) <= value < 2**31:
                raise ConfigError(f"{flag} must be a whole number in "
                                  f"[{0 if flag == '--seed' else 1}, 2**31) (got {value})")
        if settings["batch_size"] * settings["num_minibatches"] % settings["num_envs"]:
            raise ConfigError("--batch-size x --num-minibatches must be a multiple of --num-envs "
                              f"(got {settings['batch_size']} x {settings['num_minibatches']} and "
                              f"{settings['num_envs']})")
        if args.evals < 2 or args.trials < 1 or steps < per_update * (args.evals - 1):
            raise ConfigError(f"--evals must be >= 2, --trials >= 1 and --steps >= {per_update} x "
                              f"(evals - 1) (got {args.evals}, {args.trials}, {steps})")
        cfg = preset("gpu")
        cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, backend=args.backend),
                                  eval_trials=args.trials, seed=args.seed)
        validate(cfg)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    env = NavEnv(cfg.env)
    layouts = evaluation.scenario_layouts(cfg.eval_scenario, cfg.eval_trials, cfg.eval_seed,
                                        env.config.arena)
    curve = {"env_steps": [], "wall_s": [], "since_start_s": [], "success": [], "collision": [],
             "timeout": []}
    started = loop.process_start_time()
    finals: dict = {}
    t0 = time.time()
    eval_s = [0.0]

    def on_params(step, make_policy, params):
        t = time.time()
        rollout = evaluation.run_trials(BraxActor(make_policy), env, layouts, cfg.eval_seed, params=params)
        summary = evaluation.summarize(rollout.outcome)
        summary["episode_length_s"] *= cfg.env.control_period_s
        eval_s[0] += time.time() - t
        curve["env_steps"].append(int(step))
        curve["wall_s"].append(time.time() - t0 - eval_s[0])
        # As mjxnav.train's eval/since_start_s: from the process's start, imports, compilation
        # and the evaluations so far included (time to success compares these).
        curve["since_start_s"].append(time.time() - started)
        for rate in ("success", "collision", "timeout"):
            curve[rate].append(summary[f"{rate}_rate"])
        finals.clear()
        finals.update(summary)
        print(f"[brax] {step / 1e6:.1f}M steps: held-out success {100 * summary['success_rate']:.1f} %, "
              f"collision {100 * summary['collision_rate']:.1f} %", file=sys.stderr, flush=True)

    kwargs = {
        "num_timesteps": steps,
        "num_evals": args.evals,
        "run_evals": False,
        "num_eval_envs": 1,
        "max_devices_per_host": 1,
        "wrap_env": True,
        "wrap_env_fn": brax_training.wrap,
        "episode_length": cfg.env.episode_steps,
        "action_repeat": 1,
        "num_envs": settings["num_envs"],
        "unroll_length": settings["unroll_length"],
        "batch_size": settings["batch_size"],
        "num_minibatches": settings["num_minibatches"],
        "num_updates_per_batch": settings["num_updates_per_batch"],
        "learning_rate": settings["learning_rate"],
        "entropy_cost": settings["entropy_cost"],
        "discounting": settings["discounting"],
        "max_grad_norm": settings["max_grad_norm"],
        "normalize_observations": settings["normalize_observations"],
        "reward_scaling": settings["reward_scaling"],
        "network_factory": functools.partial(
            brax_networks.make_ppo_networks,
            policy_hidden_layer_sizes=settings["policy_hidden_layer_sizes"],
            value_hidden_layer_sizes=settings["value_hidden_layer_sizes"]),
        "seed": args.seed,
        "policy_params_fn": on_params,
    }
    with device_put_replicated_shim():
        brax_ppo.train(env, **kwargs)
    total_s = time.time() - t0
    doc = {
        "what": "brax.training.agents.ppo.train on NavEnv (gpu preset env, backend "
                f"{args.backend}), MuJoCo Playground locomotion settings; held-out success of "
                "brax's deterministic policy on the gpu preset's evaluation layouts",
        "command": ["python -m experiments.brax_baseline", *(sys.argv[1:] if argv is None else argv)],
        "settings": settings, "env_steps": curve["env_steps"][-1], "seed": args.seed,
        "eval_scenario": cfg.eval_scenario, "eval_trials": cfg.eval_trials, "eval_seed": cfg.eval_seed,
        "curve": curve, "final": finals,
        "timing": {"total_s": total_s, "eval_s": eval_s[0], "train_s": total_s - eval_s[0]},
        "env_config": dataclasses.asdict(cfg.env), "versions": versions(), "device": device_info(),
        "jax_devices": [str(d) for d in jax.devices()],
    }
    atomic_write_json(out / "results.json", jsonable(doc))
    lo, hi = finals["success_ci95"]
    lines = [
        "# brax PPO (Playground locomotion settings) on NavEnv", "",
        (f"`{' '.join(doc['command'])}`; {doc['device'].get('device_kind', doc['device'])}; "
         f"{total_s:.0f} s in all, {eval_s[0]:.0f} s of it evaluation."), "",
        ("| env steps | wall s (training) | s since the process started | held-out success | "
         "collision | timeout |"),
        "| --- | --- | --- | --- | --- | --- |",
        *((f"| {s / 1e6:.1f} M | {w:.0f} | {p:.0f} | {100 * a:.1f} % | {100 * c:.1f} % | "
           f"{100 * t:.1f} % |")
          for s, w, p, a, c, t in zip(curve["env_steps"], curve["wall_s"], curve["since_start_s"],
                                      curve["success"], curve["collision"], curve["timeout"])),
        "", f"Final: {100 * finals['success_rate']:.1f} % [{100 * lo:.0f}, {100 * hi:.0f}] "
        f"over {cfg.eval_trials} held-out {cfg.eval_scenario} layouts.", ""]
    atomic_write(out / "results.md", "\n".join(lines).encode())
    print(f"wrote {out / 'results.json'} and {out / 'results.md'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
