"""The training run behind `python -m mjxnav.train` (`mjxnav.cli.train`): build the env and
trainer, drive the host loop over compiled chunks with this command's hooks (the NaN /
divergence stop, the periodic evaluation, metrics.jsonl / TensorBoard and the progress line,
the checkpoint), then save the policy and evaluate it."""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tensorboardX import SummaryWriter

from mjxnav import evaluation, io_safe, resources
from mjxnav.config import (
    ConfigError,
    TrainConfig,
    load_config_json,
    to_dict,
)
from mjxnav.errors import UsageError
from mjxnav.learn import checkpoint as ckpt
from mjxnav.learn import loop, ppo
from mjxnav.learn.networks import Params, critic_input_size
from mjxnav.runs.rundir import load_resume_state
from mjxnav.task import observation
from mjxnav.task.env import NavEnv

# -------------------------------------------------------------------------------- logging


class Progress:
    """A live progress line (carriage-return updates on a terminal, a line per update otherwise)."""

    def __init__(self, total_steps: int, enabled: bool):
        self.total = total_steps
        self.enabled = enabled
        self.tty = sys.stderr.isatty()
        self.last_print = 0.0

    def update(self, steps: int, steps_per_s: float, metrics: dict, final: bool = False):
        if not self.enabled:
            return
        now = time.time()
        if not (self.tty or final or now - self.last_print > 10):
            return
        self.last_print = now
        eta = (self.total - steps) / steps_per_s if steps_per_s > 0 else math.inf
        eta_s = "--:--" if not math.isfinite(eta) else str(datetime.timedelta(seconds=int(eta)))
        line = (f"[{100 * steps / self.total:5.1f}%] {steps / 1e6:7.2f}M/{self.total / 1e6:.2f}M steps"
                f" | {steps_per_s / 1e3:7.1f}k steps/s | ETA {eta_s} | return {metrics['episode/return']:7.2f}"
                f" | success {100 * metrics['episode/success']:5.1f}% | collision "
                f"{100 * metrics['episode/collision']:5.1f}%")
        end = "\n" if (final or not self.tty) else ""
        print(("\r" if self.tty else "") + line, end=end, file=sys.stderr, flush=True)


class Logger:
    """metrics.jsonl and TensorBoard scalars, one record per chunk."""

    def __init__(self, run_dir: Path, resume_iteration: int | None, enabled: bool = True):

        self.enabled = enabled
        if not enabled:  # another process of a multi-host run writes the logs
            return
        self.path = run_dir / "metrics.jsonl"
        if resume_iteration is not None and self.path.exists():
            # Drop the records a crashed run wrote after its last checkpoint: they are redone.
            kept, torn = _records_up_to(self.path, resume_iteration)
            if torn:
                print(f"note: dropped {torn} torn or unreadable line(s) of {self.path} (a run "
                      "killed or out of disk mid-write); they are redone", file=sys.stderr)
            ckpt.atomic_write(self.path, "".join(f"{line}\n" for line in kept).encode())
        self.file = io_safe.open_append(self.path)
        self.tb = SummaryWriter(str(run_dir / "tb"), purge_step=resume_iteration)

    def log(self, record: dict):
        if not self.enabled:
            return
        self.file.write(json.dumps(record) + "\n")
        self.file.flush()
        step = record["env_steps"]
        for k, v in record.items():
            if isinstance(v, (int, float)) and k not in ("iteration", "env_steps"):
                self.tb.add_scalar(k, v, step)

    def close(self, quiet: bool = False):
        """Close metrics.jsonl and TensorBoard; with `quiet` (on the way out of an error, a full
        disk say) their own write errors are swallowed, so the error reported stays one line."""
        if not self.enabled or self.file is None:
            return
        file, self.file = self.file, None
        try:
            file.close()
        except OSError:
            if not quiet:
                raise
        try:
            self.tb.close()
        except Exception:  # tensorboardX raises whatever its writer raised
            # Mark its writers closed, or tensorboardX's own atexit close (one per file writer)
            # retries and prints a traceback at exit.
            for writer in (self.tb.all_writers or {}).values():
                writer.event_writer._closed = True
            if not quiet:
                raise


def _records_up_to(path: Path, iteration: int) -> tuple[list[str], int]:
    """(lines of metrics.jsonl whose record's iteration is at most `iteration`, count of torn
    lines dropped: not JSON, not an object, or without an integer iteration)."""
    kept, torn = [], 0
    for line in path.read_bytes().decode("utf-8", errors="replace").splitlines():
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except ValueError:
            record = None
        if not isinstance(record, dict) or type(record.get("iteration")) is not int:
            torn += 1
        elif record["iteration"] <= iteration:
            kept.append(line)
    return kept, torn


@dataclasses.dataclass
class Built:
    """What a run needs before anything is written: the environment, the trainer and, with
    `init_policy`, the loaded policy's parameters."""

    env: object
    trainer: object
    init_params: object = None


def build(cfg: TrainConfig, init_policy: bool = True) -> Built:
    """The environment and the trainer of cfg, and with `init_policy` (False for a resume,
    which restores its checkpoint) the parameters of `cfg.init_policy`; a one-line UsageError
    for what only shows here (a physics_dt_s that is not the model's timestep, too many
    devices, an init policy that does not fit)."""

    try:
        env = NavEnv(cfg.env)
    except ConfigError:
        raise
    except (ValueError, FileNotFoundError) as e:
        raise UsageError(str(e).splitlines()[0]) from None
    devices = jax.devices()
    if cfg.num_devices:
        if cfg.num_devices > len(devices):
            raise UsageError(f"num_devices must be at most the {len(devices)} devices JAX sees "
                             f"(got {cfg.num_devices})")
        devices = devices[:cfg.num_devices]
    trainer = ppo.make_parallel_train(cfg, env, devices)
    check_memory(cfg, env, trainer)
    init = load_init_policy(cfg, trainer.networks) if cfg.init_policy and init_policy else None
    return Built(env, trainer, init)


def load_init_policy(cfg: TrainConfig, networks) -> Params:
    """The `cfg.init_policy` policy's parameters, after checking that its actor is this config's:
    the same observation (layout, scales, frame), hidden widths, LiDAR encoder and parameter
    shapes; a one-line UsageError naming what differs (CheckpointError for an unreadable file)."""
    path = cfg.init_policy
    policy = ckpt.load_policy(path)
    mine, theirs = observation.layout(cfg.env), observation.layout(policy.env_config)
    if mine.describe() != theirs.describe():
        field = next((k for k in sorted(set(mine.describe()) | set(theirs.describe()))
                      if mine.describe().get(k) != theirs.describe().get(k)), "?")
        raise UsageError(f"--init-policy {path}: its observation differs from this config's "
                         f"(field {field!r}; {theirs.size} values, here {mine.size})")
    for name in ("hidden_sizes", "lidar_encoder", "pool_beams", "conv_channels", "conv_kernels",
                 "conv_strides"):
        if getattr(policy.ppo_config, name) != getattr(cfg.ppo, name):
            raise UsageError(f"--init-policy {path}: its actor has ppo.{name} "
                             f"{getattr(policy.ppo_config, name)!r}, this config "
                             f"{getattr(cfg.ppo, name)!r}")
    want = jax.eval_shape(networks.init, jax.random.PRNGKey(0))

    def shapes(tree):
        return jax.tree.map(lambda x: (tuple(x.shape), str(x.dtype)), tree)

    if shapes(policy.params.actor) != shapes(want.actor) or shapes(policy.params.log_std) != shapes(want.log_std):
        raise UsageError(f"--init-policy {path}: its actor's parameter shapes are not this "
                         "config's actor's")
    return policy.params


def with_init_policy(trainer, state, params):
    """`state` (fresh from `trainer.init`) with the actor and log-std of `params`; the critic
    and Adam's (zero) moments stay as initialized."""
    host = trainer.to_host(state)
    loaded = host.params.replace(actor=jax.tree.map(jnp.asarray, params.actor),
                                 log_std=jnp.asarray(params.log_std))
    return trainer.to_device(host.replace(params=loaded))


def check_memory(cfg: TrainConfig, env, trainer) -> None:
    """A one-line `resources.TooLarge` when the training state and one rollout of
    `num_envs x unroll_length` steps (observations for the actor and the critic, and a few
    scalars per step), or the `eval_trials` trials of an evaluation, cannot fit the device."""
    state = resources.tree_bytes(jax.eval_shape(trainer.init, jax.random.PRNGKey(0)))
    per_step = 4 * (2 * critic_input_size(cfg.env, cfg.ppo) + 32)
    rollout_bytes = cfg.ppo.num_envs * cfg.ppo.unroll_length * per_step
    resources.check_fits(state + rollout_bytes, f"ppo.num_envs {cfg.ppo.num_envs} x "
                         f"ppo.unroll_length {cfg.ppo.unroll_length}")
    evaluation.check_trials_fit(env, cfg.eval_trials, f"eval_trials {cfg.eval_trials}")


def _chunk_summary(metrics: dict) -> dict:
    """Each metric over the chunk's iterations, as a Python float: `episode/*` per episode that
    ended in the chunk, the rest per iteration (`loop.chunk_means`)."""
    return {k: float(v) for k, v in loop.chunk_means(metrics).items()}


class EvalWarmup:
    """The held-out evaluation flown once with the initial policy in a background thread, so
    that its programs (layouts, the batched rollout, the failure classes) compile while the
    first chunk trains and the first evaluation finds them compiled (`TrainConfig.eval_warmup`).

    `wait()` blocks until it is done and returns the seconds it waited; `seconds` is how long
    the warm-up took (None before it ended). A failed warm-up is ignored: the evaluation that
    follows compiles for itself and raises what is wrong."""

    def __init__(self, evaluate: Callable[[], object]):
        self.seconds: float | None = None
        self.error: Exception | None = None
        self._thread = threading.Thread(target=self._run, args=(evaluate,), daemon=True,
                                        name="mjxnav-eval-warmup")
        self._thread.start()

    def _run(self, evaluate) -> None:
        t0 = time.time()
        try:
            evaluate()
        except Exception as e:  # noqa: BLE001 - the real evaluation reports it
            self.error = e
        self.seconds = time.time() - t0

    def wait(self) -> float:
        t0 = time.time()
        self._thread.join()
        return time.time() - t0


DIVERGENCE_METRICS = ("ppo/loss", "ppo/value_loss", "ppo/grad_norm")
"""Per-iteration metrics whose magnitude above `divergence_limit` stops the run."""


def _divergence(metrics: dict, limit: float) -> str | None:
    """A description of the first metric of DIVERGENCE_METRICS above limit, or None."""
    for name in DIVERGENCE_METRICS:
        if name in metrics:
            v = np.abs(np.asarray(metrics[name], np.float64))
            if np.any(v > limit):
                return f"{name} reached {float(np.max(v)):.3g} (above divergence_limit={limit:g})"
    return None


def run(cfg: TrainConfig, run_dir: Path, preset_name: str, resume: bool,
        built: Built | None = None) -> dict:
    """Train (or resume) in run_dir; returns the final summary. See the module docstring."""

    built = built or build(cfg)
    trainer = built.trainer
    writer = jax.process_index() == 0
    key = jax.random.PRNGKey(cfg.seed)
    meta = {"config": to_dict(cfg), "preset": preset_name}
    start_iteration = 0
    # Time and metrics of the earlier segments of a resumed run (saved in every checkpoint).
    prior = {"wall_s": 0.0, "compile_s": 0.0, "steady_time_s": 0.0, "steady_steps": 0,
             "eval_s": 0.0, "chunk_time_s": 0.0, "chunk_steps": 0, "segments": 0}
    last_metrics = None
    if resume:
        state, saved, found = load_resume_state(run_dir, jax.eval_shape(trainer.init, key),
                                                 meta["config"])
        state = trainer.to_device(state)
        start_iteration = int(state.iteration)
        prior.update(saved.get("timing", {}))
        last_metrics = saved.get("last_metrics")
        if trainer.num_iterations < start_iteration:
            done = int(state.env_steps)
            raise UsageError(f"--ppo.total-timesteps {cfg.ppo.total_timesteps:,} is below the "
                             f"{done:,} env steps {run_dir} has already trained: give at least "
                             f"{done:,}")
        print(f"resuming {run_dir} from {found.name} (iteration {start_iteration})", file=sys.stderr)
        if writer:
            _record_budget(run_dir, meta)
    else:
        if writer:
            ckpt.atomic_write_json(run_dir / "config.json", meta)
            ckpt.atomic_write_json(run_dir / "meta.json", {
                "versions": ckpt.versions(), "device": ckpt.device_info(),
                "num_devices": trainer.num_devices, "num_processes": jax.process_count(),
                "argv": sys.argv, "started": datetime.datetime.now().isoformat(timespec="seconds")})
        state = trainer.init(key)
        if built.init_params is not None:
            state = with_init_policy(trainer, state, built.init_params)
            print(f"actor and log-std from --init-policy {cfg.init_policy}; a fresh critic",
                  file=sys.stderr)

    total_steps = trainer.num_iterations * trainer.steps_per_iteration
    if total_steps != cfg.ppo.total_timesteps:
        print(f"note: ppo.total_timesteps {cfg.ppo.total_timesteps:,} rounded up to {total_steps:,}"
              f" (whole chunks of {trainer.steps_per_iteration * cfg.iterations_per_chunk:,} steps)",
              file=sys.stderr)
    logger = Logger(run_dir, start_iteration if resume else None, enabled=writer)
    try:
        return _train(cfg, run_dir, built, meta, state, prior, last_metrics, start_iteration, logger)
    finally:
        logger.close(quiet=True)  # already closed unless an error is on its way out


def _log_final(run_dir: Path, state, final: dict, since_start_s: float) -> None:
    """The final evaluation as the last record of metrics.jsonl (`"final_eval": true`), with
    when it ended: `eval/since_start_s` as the periodic evaluations have it."""
    record = {"iteration": int(state.iteration), "env_steps": int(state.env_steps),
              "final_eval": True, "eval/since_start_s": since_start_s,
              **{f"eval/{k}": v for k, v in final.items() if isinstance(v, (int, float))}}
    with io_safe.open_append(run_dir / "metrics.jsonl") as f:
        f.write(json.dumps(record) + "\n")


def _record_budget(run_dir: Path, meta: dict) -> None:
    """Rewrite config.json with a resume's `--ppo.total-timesteps` when it changed the budget,
    so that a later `--resume` without the flag continues to the same end."""
    path = run_dir / "config.json"
    try:
        saved = load_config_json(path)
    except ConfigError:
        saved = {}
    old = saved.get("config", {}).get("ppo", {}).get("total_timesteps")  # parse_args read it
    new = meta["config"]["ppo"]["total_timesteps"]
    if old != new:
        ckpt.atomic_write_json(path, {**saved, **meta})
        print(f"ppo.total_timesteps {old if old is None else format(old, ',')} -> {new:,}: recorded "
              f"in {path}", file=sys.stderr)


def _train(cfg: TrainConfig, run_dir: Path, built: Built, meta: dict, state, prior: dict,
           last_metrics, start_iteration: int, logger: Logger) -> dict:
    """The chunks from `start_iteration`, then the policy, its final evaluation and the summary."""
    env, trainer = built.env, built.trainer
    writer = jax.process_index() == 0
    progress = Progress(trainer.num_iterations * trainer.steps_per_iteration, cfg.progress)
    chunk_steps = trainer.steps_per_iteration * cfg.iterations_per_chunk
    first_chunk = start_iteration // cfg.iterations_per_chunk
    print(f"training {cfg.env.scenario} ({cfg.env.backend}) for {trainer.num_iterations * trainer.steps_per_iteration:,}"
          f" steps: {cfg.ppo.num_envs} envs x {cfg.ppo.unroll_length} steps x {trainer.num_iterations} "
          f"iterations on {trainer.num_devices} {jax.default_backend()} device(s) -> {run_dir}",
          file=sys.stderr)

    clock = loop.Clock()
    started = loop.process_start_time()

    def since_start() -> float:
        """Seconds since the command started (the interpreter's start and imports included)."""
        return time.time() - started
    warm = {"wait_s": 0.0}

    def evaluate(params, warming: bool = False) -> dict:
        """The held-out evaluation of a policy mean: `evaluate.summarize`'s figures. Except in
        the warm-up itself (`warming`), it first waits for the warm-up to end: the warm-up's
        thread may find itself in `warm` already, and joining itself would fail."""
        if "warmup" in warm and not warming:
            warm["wait_s"] += warm["warmup"].wait()
        policy = ckpt.Policy(trainer.networks, params, cfg.env, cfg.ppo, str(run_dir))
        results, _ = evaluation.evaluate(policy, (cfg.eval_scenario,), cfg.eval_trials, cfg.eval_seed, env=env)
        return results

    def host_params(state):
        return trainer.to_host(state).params if trainer.num_devices > 1 else state.params

    if cfg.eval_warmup and jax.process_count() == 1:
        # A copy: the first chunk donates the state's buffers, these parameters among them,
        # possibly before the warm-up's rollout has read them.
        initial = jax.tree_util.tree_map(jnp.copy, host_params(state))
        warm["warmup"] = EvalWarmup(lambda: evaluate(initial, warming=True))

    def timing() -> dict:
        """The run's time so far, over every segment."""
        return {"wall_s": prior["wall_s"] + clock.elapsed(),
                "compile_s": prior["compile_s"] + (clock.compile_s or 0.0),
                "steady_time_s": prior["steady_time_s"] + clock.steady_s,
                "steady_steps": prior["steady_steps"] + clock.steady_chunks * chunk_steps,
                "eval_s": prior["eval_s"] + clock.eval_s,
                "chunk_time_s": prior["chunk_time_s"] + clock.chunk_s,
                "chunk_steps": prior["chunk_steps"] + clock.chunks * chunk_steps,
                "segments": prior["segments"] + 1}

    def check(chunk: loop.Chunk) -> None:
        """Stop on a NaN or a diverged loss, naming the last good checkpoint."""
        nan = float(np.mean(chunk.metrics["nan"])) > 0
        diverged = _divergence(chunk.metrics, cfg.divergence_limit)
        if nan or diverged:
            iteration = int(chunk.state.iteration)
            logger.close()
            good = ckpt.list_checkpoints(run_dir)
            where = f"the last good checkpoint is {good[-1]}" if good else "no checkpoint was written yet"
            what = "NaN in the loss or parameters" if nan else f"training diverged: {diverged}"
            raise FloatingPointError(f"{what} during iterations "
                                     f"{iteration - cfg.iterations_per_chunk + 1}..{iteration}; "
                                     f"stopped, {where}")

    def periodic_eval(chunk: loop.Chunk) -> dict:
        """The held-out evaluation of the chunk's policy mean, and when it ended."""
        result = evaluate(host_params(chunk.state))[cfg.eval_scenario]
        return {**result, "since_start_s": since_start()}

    def log(chunk: loop.Chunk, clock: loop.Clock) -> None:
        """One metrics.jsonl / TensorBoard record and the progress line."""
        nonlocal last_metrics
        summary = _chunk_summary(chunk.metrics)
        env_steps = int(chunk.state.env_steps)
        rate = (clock.steady_chunks * chunk_steps / clock.steady_s if clock.steady_s > 0
                else chunk_steps / chunk.seconds)
        record = {"iteration": int(chunk.state.iteration), "env_steps": env_steps,
                  "wall_s": prior["wall_s"] + chunk.wall_s,
                  "since_start_s": chunk.wall_s + (clock.start - started), "steps_per_s": rate,
                  **summary}
        if clock.chunks == 1:  # the segment's first chunk: its time is mostly compilation
            record["compile_s"] = clock.compile_s
        if chunk.evaluation is not None:
            record.update({f"eval/{k}": v for k, v in chunk.evaluation.items()
                           if isinstance(v, (int, float))})
            record["eval_s"] = prior["eval_s"] + clock.eval_s
        logger.log(record)
        last_metrics = summary
        progress.update(env_steps, rate, summary, final=chunk.last)

    def save(chunk: loop.Chunk, clock: loop.Clock) -> None:
        """An atomic checkpoint of the whole state, with the run's timing."""
        host_state = trainer.to_host(chunk.state)  # every process takes part in the gather
        if writer:
            try:
                ckpt.save_checkpoint(run_dir, host_state, {**meta, "timing": timing(),
                                                           "last_metrics": _chunk_summary(chunk.metrics)})
            except OSError as e:
                logger.close()
                raise UsageError(f"cannot write a checkpoint in {run_dir / ckpt.CHECKPOINT_DIR}: "
                                 f"{e.strerror or e}; the last good checkpoint is kept") from None

    schedule = loop.Schedule(num_chunks=trainer.num_chunks, first_chunk=first_chunk,
                             eval_every=cfg.eval_every_chunks,
                             checkpoint_every=cfg.checkpoint_every_chunks)
    state, clock = loop.run_chunks(trainer.train_chunk, state, schedule,
                                   loop.Hooks(check=check, evaluate=periodic_eval, log=log,
                                              checkpoint=save), clock)
    cache_size = trainer.train_chunk._cache_size()
    total = timing()
    train_s = total["wall_s"] - total["eval_s"]
    logger.close()

    params = trainer.to_host(state).params
    policy = ckpt.Policy(trainer.networks, params, cfg.env, cfg.ppo, str(run_dir))
    if writer:  # before the final evaluation, which must not be able to lose it
        ckpt.save_policy(run_dir, params, cfg, {"env_steps": int(state.env_steps), "seed": cfg.seed})
    results = evaluate(params)
    final_at = since_start()
    if not writer:
        return {}
    eval_dir = io_safe.claim_folder(run_dir / ("eval" if i == 1 else f"eval-{i}") for i in range(1, 10_000))
    if eval_dir.name != "eval":
        print(f"{run_dir / 'eval'} holds another evaluation: the final evaluation goes to {eval_dir}",
              file=sys.stderr)
    evaluation.write_results(eval_dir, results, policy, cfg.eval_trials, cfg.eval_seed, True)
    final = results[cfg.eval_scenario]
    _log_final(run_dir, state, final, final_at)
    if total["steady_time_s"] > 0:
        steps_per_s, rate_note = total["steady_steps"] / total["steady_time_s"], "after compilation"
    elif total["chunk_time_s"] > 0:  # every segment ran a single chunk
        steps_per_s, rate_note = total["chunk_steps"] / total["chunk_time_s"], "including compilation"
    else:
        steps_per_s, rate_note = None, "no chunk trained"
    summary = {
        "env_steps": int(state.env_steps),
        "iterations": int(state.iteration),
        "train_wall_s": train_s,
        "periodic_eval_s": total["eval_s"],
        "compile_s": total["compile_s"],
        "steps_per_s": steps_per_s,
        "steps_per_s_measured": rate_note,
        "segments": total["segments"],
        "compilations_of_train_chunk": cache_size,
        "final_train_metrics": last_metrics,
        "eval": {"scenario": cfg.eval_scenario, "trials": cfg.eval_trials, "folder": eval_dir.name,
                 "since_start_s": final_at, **final},
        "eval_warmup_s": warm["warmup"].seconds if "warmup" in warm else None,
        "eval_warmup_wait_s": warm["wait_s"],
        "eval_warmup_error": (repr(warm["warmup"].error) if "warmup" in warm
                              and warm["warmup"].error is not None else None),
        "total_wall_s": prior["wall_s"] + clock.elapsed(),
        "since_start_s": since_start(),
    }
    ckpt.atomic_write_json(run_dir / "summary.json", summary)
    lo, hi = final["success_ci95"]
    print(f"final evaluation, {cfg.eval_scenario}, {cfg.eval_trials} held-out trials: success "
          f"{100 * final['success_rate']:.0f} % [95 % CI {100 * lo:.0f}-{100 * hi:.0f}], collision "
          f"{100 * final['collision_rate']:.0f} %, timeout {100 * final['timeout_rate']:.0f} %"
          f" ({summary['total_wall_s']:.0f} s)")
    print(f"policy: {run_dir / ckpt.POLICY_JSON}")
    return summary
