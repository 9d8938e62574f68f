"""The wall-size result, settled (issue 41, items 3-4): which part of the recipe removes the
paper's wall-size effect, and whether a larger arena still teaches less.

    python -m experiments.wall_size_decisive train --arm A --arena 6x6 --seeds 0,1,2,3,4 --out runs/decisive
    python -m experiments.wall_size_decisive evaluate --runs runs/decisive \
        --out experiments/results/wall_size_ablation/decisive
    python -m experiments.wall_size_decisive train --arm B --arena 12x12 --seeds 0,1 --out /tmp/d --budget toy

The paper reports 65 / 33 / 11 % success in its randomized environment for policies trained in
6x6 / 9x9 / 12x12 m arenas; the recipe's reproduction (`experiments/results/wall_size_ablation/
full/`) gives 6.9 / 28.3 / 44.5 %, the other way round. Arms (one function each below, building
its TrainConfig from a preset; `ARMS` lists what each trains in):

- **A** (`arm_a`): today's recipe, the `gpu` preset on the rigid backend, trained in the arena;
- **B** (`arm_b`): the paper's objective on the same parallel optimizer: the `gpu` preset's PPO
  batch layout (4,096 envs x 32 steps, 8 minibatches x 4 epochs, lr 3e-3 decayed linearly, GAE
  lambda 0.95, gradient clip 0.5), but Eq. 3's reward as printed (`RewardConfig()`: approach
  distance, no R_clear), no privileged critic, no path shaping, a 64-64 MLP on the raw ranges,
  a 15 m goal scale, a 3 m/s command limit and the fixed action variance 0.6 I, as the `paper`
  preset has them; evaluated with the mean and with sampled actions;
- **C-A**, **C-B** (`arm_c`): A and B at 10 M steps in place of 40 M (the budget test);
- **D** (`arm_d`): the mechanism: A in 12x12 with a 10 m LiDAR and in 6x6 with a 2.5 m one
  (`env.lidar.range_m`), so the wall's share of the scan matches the other arena's.

Each arm-arena trains 5 seeds in one `mjxnav.runs.sweep.run_sweep` (one vmapped program),
40 M steps per member (C: 10 M), with the sweep's periodic evaluation on 500 held-out `random`
layouts every 4 chunks (5.2 M steps), a checkpoint at each. `train` writes an `mjxnav.sweep`
folder `OUT/<arm>/<arena>/`; run again, it resumes a stopped one from its newest checkpoint (the
sweep's `--resume` machinery: the same numbers as a run that never stopped) and skips a
finished one, so a killed GPU call is simply run again. SIGTERM (what `timeout` sends)
checkpoints the running chunk and exits with status 143.

`evaluate` flies every finished member on `EVAL_SCENARIOS` (`rooms-6`, `rooms-9`, `rooms-12`,
`rooms-6-12`: `random`'s rooms with no cylinders and a 1.5 m gap in three size bands and the
whole range; `random`; `table3-unseen`: Table 3's room with free-standing boxes and cylinder
radii training never shows), 500 trials each, the policy mean (B and C-B also sampled), all
members of a sweep in one batched rollout. It keeps each sweep's figures in
`RUNS/<arm>/<arena>/decisive_eval.json` (a killed evaluation resumes) and writes results.json,
results.md, curves.json and the figures (`experiments/decisive_report.py`).
`--budget toy` trains the same arms with 16 envs and 512 steps per member (C: 256), a CPU test.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from experiments import common, decisive_report
from mjxnav.config import TrainConfig, from_dict, override, preset, to_dict

NAME = "wall_size_decisive"
TRAIN_ARENAS = ("6x6", "9x9", "12x12")
ARMS = {"A": TRAIN_ARENAS, "B": TRAIN_ARENAS, "C-A": TRAIN_ARENAS, "C-B": TRAIN_ARENAS,
        "D": ("6x6", "12x12")}
"""Arm -> the arenas it trains in."""
SAMPLED_ARMS = ("B", "C-B")
"""Arms evaluated with sampled actions as well as the mean (the paper's fixed 0.6 I policy)."""
EVAL_SCENARIOS = ("rooms-6", "rooms-9", "rooms-12", "rooms-6-12", "random", "table3-unseen")
ROOM_SCENARIOS = ("rooms-6", "rooms-9", "rooms-12")
"""The test rooms by size band, the x axis of the test-room-size figure."""
EVAL_SEED = 2024
"""Seed of the evaluation layouts (the sweeps' periodic evaluation uses eval_seed 12345)."""
EVAL_TRIALS = 500
FULL_STEPS = 40_000_000
"""Steps per member of A, B and D (31 chunks of 4,096 x 32 x 10 steps: 40.6 M)."""
BUDGET_STEPS = 10_000_000
"""Steps per member of the budget arms C-A and C-B (8 chunks: 10.5 M)."""
EVAL_EVERY_CHUNKS = 4
"""Periodic held-out evaluation and checkpoint every 4 chunks of the gpu batch: 5.2 M steps."""
D_LIDAR_RANGE_M = {"12x12": 10.0, "6x6": 2.5}
"""Arm D's LiDAR range per arena (the paper's and A's is 5 m)."""
BUDGETS = ("full", "toy")
TOY = {"ppo.num_envs": 16, "ppo.unroll_length": 16, "ppo.num_minibatches": 2, "ppo.num_epochs": 2,
       "env.episode_steps": 100, "iterations_per_chunk": 1, "eval_every_chunks": 1,
       "checkpoint_every_chunks": 1, "eval_trials": 4}
"""What `--budget toy` changes in every arm: the sizes, never what the arm is."""
EVAL_FILE = "decisive_eval.json"


def _periodic(cfg: TrainConfig, arena: str, steps: int, budget: str) -> TrainConfig:
    """`cfg` trained in `arena` for `steps` per member, evaluated on 500 `random` layouts every
    5.2 M steps; `budget` "toy" shrinks the sizes (`TOY`, steps / 78,125)."""
    if budget not in BUDGETS:
        raise ValueError(f"--budget must be one of {', '.join(BUDGETS)} (got {budget!r})")
    cfg = override(cfg, {"env.scenario": arena, "env.backend": "rigid", "ppo.total_timesteps": steps,
                         "eval_scenario": "random", "eval_trials": EVAL_TRIALS,
                         "eval_every_chunks": EVAL_EVERY_CHUNKS,
                         "checkpoint_every_chunks": EVAL_EVERY_CHUNKS, "progress": False})
    if budget == "toy":
        cfg = override(cfg, {**TOY, "ppo.total_timesteps": steps * 512 // FULL_STEPS})
    return cfg


def arm_a(arena: str, budget: str = "full", steps: int = FULL_STEPS) -> TrainConfig:
    """A: the `gpu` preset (docs/recipe.md: path-distance R_dis, privileged critic, R_clear,
    5 m goal scale, 2 m/s command limit, 256-256 over the min-pooled LiDAR, learned std) on
    the rigid backend, trained in `arena` in place of the preset's random mix."""
    return _periodic(preset("gpu"), arena, steps, budget)


def arm_b(arena: str, budget: str = "full", steps: int = FULL_STEPS) -> TrainConfig:
    """B: the paper's objective and policy on the `gpu` preset's parallel optimizer.

    From the `gpu` preset: the PPO batch layout and schedule (4,096 envs x 32 steps, 8
    minibatches x 4 epochs, lr 3e-3 decayed linearly; GAE lambda 0.95 and a 0.5 gradient clip,
    where the paper has Monte-Carlo returns and 20 full-batch updates of 4,056 steps). From
    the paper (the `paper` preset's env and policy): Eq. 3's reward as printed
    (`RewardConfig()`: R_dis on the straight-line approach, k_clear = 0), a critic reading the
    observation only, a 64-64 MLP on the raw 417 ranges, a 15 m goal scale, a 3 m/s command
    limit per axis and the fixed action variance 0.6 I (Eq. 1)."""
    paper = preset("paper")
    gpu = preset("gpu")
    ppo = dataclasses.replace(gpu.ppo, privileged_critic=False, lidar_encoder="mlp",
                              hidden_sizes=paper.ppo.hidden_sizes, action_std=paper.ppo.action_std,
                              action_variance=paper.ppo.action_variance)
    env = dataclasses.replace(gpu.env, reward=paper.env.reward, goal_scale_m=paper.env.goal_scale_m,
                              max_speed_cmd_mps=paper.env.max_speed_cmd_mps)
    return _periodic(dataclasses.replace(gpu, env=env, ppo=ppo), arena, steps, budget)


def arm_c(base: str, arena: str, budget: str = "full") -> TrainConfig:
    """C-A or C-B: arm `base` ("A" or "B") at 10 M steps per member in place of 40 M."""
    return {"A": arm_a, "B": arm_b}[base](arena, budget, BUDGET_STEPS)


def arm_d(arena: str, budget: str = "full") -> TrainConfig:
    """D: arm A with the LiDAR range of `D_LIDAR_RANGE_M` (12x12: 10 m, 6x6: 2.5 m): the
    enclosure fills as much of the scan as the other arena's does at 5 m."""
    if arena not in D_LIDAR_RANGE_M:
        raise ValueError(f"arm D trains in {', '.join(D_LIDAR_RANGE_M)} (got {arena!r})")
    return override(arm_a(arena, budget), {"env.lidar.range_m": D_LIDAR_RANGE_M[arena]})


def arm_config(arm: str, arena: str, budget: str = "full") -> TrainConfig:
    """The TrainConfig of one arm-arena (the module docstring); ValueError for a pair not in
    `ARMS`."""
    if arm not in ARMS:
        raise ValueError(f"--arm must be one of {', '.join(ARMS)} (got {arm!r})")
    if arena not in ARMS[arm]:
        raise ValueError(f"arm {arm} trains in {', '.join(ARMS[arm])} (got {arena!r})")
    if arm == "A":
        return arm_a(arena, budget)
    if arm == "B":
        return arm_b(arena, budget)
    if arm == "D":
        return arm_d(arena, budget)
    return arm_c(arm[-1], arena, budget)


# ---------------------------------------------------------------------------------- train


def train(arm: str, arena: str, seeds, runs: str | Path, budget: str = "full",
          argv=None, log=common.log) -> int:
    """Train (or resume, or skip when finished) the sweep of `arm` in `arena` into
    runs/<arm>/<arena>/; returns 0 when it is finished, `EXIT_STOPPED` when SIGTERM stopped it."""
    from mjxnav.errors import EXIT_STOPPED
    from mjxnav.learn import loop
    from mjxnav.learn.checkpoint import atomic_write_json
    from mjxnav.runs import sweep, sweep_report

    config = arm_config(arm, arena, budget)
    members = sweep.make_members(list(seeds), {})
    folder = Path(runs) / arm / arena
    command = ["python -m experiments.wall_size_decisive", *(argv if argv is not None else sys.argv[1:])]
    resume = (folder / "config.json").is_file()
    if resume:
        saved_config, saved_members, command = sweep.load_sweep(folder) if not (
            folder / "results.json").is_file() else _finished(folder)
        if to_dict(saved_config) != to_dict(config) or saved_members != members:
            raise ValueError(f"{folder} holds a sweep of another config or other seeds: "
                             "choose another --out")
        if (folder / "results.json").is_file():
            log(f"{arm} {arena}: finished already ({folder})")
            return 0
    else:
        folder.mkdir(parents=True, exist_ok=True)
        atomic_write_json(folder / "config.json", sweep_report.sweep_record(config, members, command))
    log(f"{arm} {arena}: {len(members)} members x {config.ppo.num_envs} envs, "
        f"{config.ppo.total_timesteps:,} steps each ({budget}) -> {folder}")
    with loop.StopOnSignal() as stop:
        result = sweep.run_sweep(config, members, log, out=folder, resume=resume, stop=stop)
    if result.stopped:
        log(f"{arm} {arena}: stopped after {result.curves['env_steps'][-1]:,} steps per member, "
            "checkpointed; the same command resumes it")
        return EXIT_STOPPED
    sweep_report.write_outputs(folder, config, result, command)
    log(f"{arm} {arena}: finished in {result.timing['train_s']:.0f} s "
        f"({result.timing['steps_per_s_all_members'] or 0:,.0f} steps/s)")
    return 0


def _finished(folder: Path):
    """(config, members, argv) of a finished sweep folder (its config.json)."""
    from mjxnav.runs import sweep

    saved = json.loads((folder / "config.json").read_text())
    return (from_dict(TrainConfig, saved["config"]),
            sweep.make_members(saved["grid"]["seeds"], dict(saved["grid"]["sets"])), saved["argv"])


# ------------------------------------------------------------------------------- evaluate


@dataclasses.dataclass(frozen=True)
class MembersActor:
    """A sweep's members flown in one rollout: params stacked (M, ...), the trials laid out
    member by member (`trials` each), every environment acting with its member's policy."""

    networks: object
    members: int
    trials: int
    deterministic: bool = True

    def init(self, params, layouts, obs):
        return ()

    def act(self, params, carry, obs, info, key):
        import jax
        import jax.numpy as jnp

        every = jax.vmap(lambda p: self.networks.act(p, obs, key, self.deterministic))(params)
        owner = jnp.arange(obs.shape[0]) // self.trials
        return every[owner, jnp.arange(obs.shape[0])], carry


def evaluate_members(policies, scenarios, trials: int, seed: int, deterministic: bool = True,
                     env=None) -> list[dict]:
    """Per member (a list of `Policy` of one architecture and env), {scenario: summarize's
    dict}: every member flies the same `trials` held-out layouts of each scenario, all members
    in one batched rollout."""
    import jax
    import jax.numpy as jnp

    from mjxnav import evaluation

    env = env or common.evaluation_env(policies[0].env_config)
    m = len(policies)
    actor = MembersActor(policies[0].networks, m, trials, bool(deterministic))
    params = jax.tree.map(lambda *xs: jnp.stack(xs), *[p.params for p in policies])
    out = [{} for _ in policies]
    for name in scenarios:
        layouts = evaluation.scenario_layouts(name, trials, seed, env.config.arena)
        tiled = jax.tree.map(lambda x: jnp.concatenate([x] * m), layouts)
        rollout = evaluation.run_trials(actor, env, tiled, seed, params=params)
        outcome = {k: np.asarray(v) for k, v in rollout.outcome.items()}
        for i in range(m):
            s = evaluation.summarize({k: v[i * trials:(i + 1) * trials] for k, v in outcome.items()})
            s["episode_length_s"] *= env.config.control_period_s
            out[i][name] = s
    return out


def sweep_folders(runs: str | Path, arms=None) -> list[tuple[str, str, Path]]:
    """(arm, arena, folder) of every finished sweep under runs/<arm>/<arena>/ (of `arms`, default
    all), in `ARMS` order."""
    found = []
    for arm, arenas in ARMS.items():
        for arena in arenas:
            folder = Path(runs) / arm / arena
            if (arms is None or arm in arms) and (folder / "results.json").is_file():
                found.append((arm, arena, folder))
    return found


def evaluate_sweep(arm: str, arena: str, folder: Path, trials: int, seed: int = EVAL_SEED,
                   log=common.log) -> dict:
    """{mode: per-seed summaries} ("mean", and "sampled" for `SAMPLED_ARMS`) of one finished
    sweep, from folder/decisive_eval.json when it holds these trials, else flown and kept there."""
    from mjxnav.learn.checkpoint import atomic_write_json, jsonable, load_policy

    path = folder / EVAL_FILE
    key = {"trials": trials, "seed": seed, "scenarios": list(EVAL_SCENARIOS)}
    if path.is_file():
        cached = json.loads(path.read_text())
        if cached.get("key") == key:
            return cached
    saved = json.loads((folder / "config.json").read_text())
    seeds = [m["seed"] for m in saved["members"]]
    policies = [load_policy(folder / "members" / m["name"]) for m in saved["members"]]
    doc = {"key": key, "arm": arm, "arena": arena, "seeds": seeds, "modes": {}}
    for mode in ("mean", "sampled") if arm in SAMPLED_ARMS else ("mean",):
        t0 = time.time()
        doc["modes"][mode] = evaluate_members(policies, EVAL_SCENARIOS, trials, seed, mode == "mean")
        log(f"{arm} {arena} ({mode}): {len(policies)} members x {len(EVAL_SCENARIOS)} scenarios x "
            f"{trials} trials in {time.time() - t0:.0f} s")
    atomic_write_json(path, jsonable(doc))
    return doc


def evaluate(runs: str | Path, out: str | Path, trials: int = EVAL_TRIALS, seed: int = EVAL_SEED,
             figures: bool = True, arms=None, log=common.log) -> dict:
    """Evaluate every finished sweep under `runs` (of `arms`, default all) and write the report
    into `out` (`experiments.decisive_report`); returns results.json's document. A sweep whose
    decisive_eval.json holds these trials needs no policies: the report can be rebuilt
    anywhere from the sweeps' JSON files alone."""
    found = sweep_folders(runs, arms)
    if not found:
        raise ValueError(f"--runs {runs} holds no finished sweep <arm>/<arena>/")
    t0 = time.time()
    evals, sweeps = {}, {}
    for arm, arena, folder in found:
        evals[(arm, arena)] = evaluate_sweep(arm, arena, folder, trials, seed, log)
        sweeps[(arm, arena)] = decisive_report.sweep_summary(folder)
    doc = decisive_report.build(evals, sweeps, trials, seed, ARMS, EVAL_SCENARIOS, ROOM_SCENARIOS)
    doc["wall_s"] = time.time() - t0
    decisive_report.write(doc, Path(out), figures)
    log(f"wrote {out}")
    return doc


# ------------------------------------------------------------------------------ command line


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    p = argparse.ArgumentParser(prog=f"python -m experiments.{NAME}", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="train (or resume) one arm in one arena, all seeds in one sweep")
    t.add_argument("--arm", required=True, help=", ".join(ARMS))
    t.add_argument("--arena", required=True, help="6x6, 9x9 or 12x12 (D: 6x6 or 12x12)")
    t.add_argument("--seeds", default="0,1,2,3,4")
    t.add_argument("--out", required=True, help="runs folder; the sweep goes to OUT/<arm>/<arena>/")
    t.add_argument("--budget", default="full", help="full (GPU) or toy (CPU test)")
    e = sub.add_parser("evaluate", help="evaluate every finished sweep and write the report")
    e.add_argument("--runs", required=True, help="the folder `train --out` wrote")
    e.add_argument("--out", default=str(common.RESULTS_DIR / "wall_size_ablation" / "decisive"))
    e.add_argument("--trials", type=int, default=EVAL_TRIALS, help="trials per scenario and member")
    e.add_argument("--arms", default=",".join(ARMS), help="comma-separated arms (default all)")
    e.add_argument("--no-figures", action="store_true")
    args = p.parse_args(argv)
    try:
        if args.command == "train":
            seeds = common.parse_seeds(args.seeds)
            arm_config(args.arm, args.arena, args.budget)
            return train(args.arm, args.arena, seeds, args.out, args.budget, argv)
        if args.trials < 1:
            raise ValueError(f"--trials must be >= 1 (got {args.trials})")
        arms = [a.strip() for a in args.arms.split(",") if a.strip()]
        if not arms or any(a not in ARMS for a in arms):
            raise ValueError(f"--arms must list names from {', '.join(ARMS)} (got {args.arms!r})")
        evaluate(args.runs, args.out, args.trials, figures=not args.no_figures, arms=arms)
        return 0
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
