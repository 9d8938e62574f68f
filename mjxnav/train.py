"""`python -m mjxnav.train`: train a navigation policy with PPO.

    python -m mjxnav.train                         # preset picked for the machine (gpu or cpu)
    python -m mjxnav.train --preset paper --scenario 9x9 --seed 3 --run-dir runs/paper9
    python -m mjxnav.train --ppo.num-envs 1024 --env.lidar.noise-std-m 0.02
    python -m mjxnav.train --preset gpu-dr        # gpu, with per-episode domain randomization
    python -m mjxnav.train --env.randomization.mass -0.2 0.2 --env.randomization.obs-latency 0 3
    python -m mjxnav.train --resume runs/paper9    # continue a stopped run exactly

Every field of `mjxnav.config.TrainConfig` can be set as `--section.field value` (see
`--help`); `--preset` (paper, gpu, cpu, tiny, gpu-dr, cpu-dr) picks the starting values,
`--scenario` is short for `--env.scenario` (`--arena`, its name before, still works but is
deprecated). A run directory holds config.json (the full config), meta.json (versions,
device, command line), metrics.jsonl and TensorBoard events (tb/), checkpoints/ (written
atomically), and at the end policy.npz + policy.json (the final policy, see
`mjxnav.checkpoint`) and eval/ (the final evaluation on held-out layouts).

Bad input (an unknown preset or arena, an out-of-range value, an unwritable run directory, a
missing or incompatible checkpoint) prints one line and exits with status 2, before anything is
written. A run directory is locked (RUN_DIR/.lock) while a training writes to it: a second
training in it is refused. `--resume` verifies each checkpoint and falls back to the newest one
that loads, saying which one is damaged. A NaN in the loss or the parameters, or a loss or
gradient norm above `divergence_limit`, stops the run with status 3, keeping the last good
checkpoint.

The host loop over compiled chunks is `mjxnav.loop.run_chunks` (shared with `mjxnav.sweep`);
`run` gives it this command's hooks: the NaN / divergence stop, the periodic evaluation, the
metrics.jsonl / TensorBoard record and progress line, and the checkpoint.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import os
import socket
import sys
import time
from pathlib import Path

import jax
import numpy as np

from mjxnav import checkpoint as ckpt
from mjxnav import loop
from mjxnav.config import PRESETS, ConfigError, TrainConfig, from_dict, preset, to_dict, validate

EXIT_USAGE = 2
EXIT_NAN = 3


class UsageError(ValueError):
    """A mistake in what the user asked for; reported as one line."""


# -------------------------------------------------------------------------------- options


def default_preset() -> str:
    """`gpu` when JAX sees an accelerator, else `cpu`."""
    return "cpu" if jax.default_backend() == "cpu" else "gpu"


def parse_config_options(base: TrainConfig, args: list[str],
                         prog: str = "python -m mjxnav.train") -> TrainConfig:
    """tyro's parse of the `--section.field` options over `base`, its boxed error message turned
    into one line (a UsageError); `mjxnav.sweep` parses its options with it too."""
    import contextlib
    import io
    import re

    import tyro

    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            return tyro.cli(TrainConfig, default=base, args=args, prog=prog)
    except SystemExit as e:
        if not e.code:  # --help
            raise
        lines = []
        for line in err.getvalue().splitlines()[1:]:  # below the box's title
            line = re.sub(r"[│╭╮╰╯|]", " ", line).strip()
            if line.startswith("For full helptext"):
                break
            if line and not re.fullmatch(r"[-─━═+\s]+", line):  # not a rule of the box
                lines.append(line)
        message = " ".join(lines) or "could not parse the options (see --help)"
        # A config's own check (in __post_init__) already names the field: drop tyro's preamble.
        message = re.sub(r"^Error parsing [\w.]+: (?=[\w.]+ must )", "", re.sub(r"\s+", " ", message))
        err = io.StringIO()  # nothing of the box is shown
        raise UsageError(re.sub(r"\s+", " ", message)) from None
    finally:
        sys.stderr.write(err.getvalue())


def parse_args(argv: list[str] | None) -> tuple[TrainConfig, str, Path | None]:
    """(config, preset name, resume dir or None) from the command line."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--preset", default=None)
    pre.add_argument("--scenario", default=None)
    pre.add_argument("--arena", default=None)  # deprecated alias of --scenario
    pre.add_argument("--resume", default=None)
    known, rest = pre.parse_known_args(argv)
    if any(a in ("-h", "--help") for a in rest):
        print(__doc__)
        print("options: --preset {" + ",".join(PRESETS) + "}  --scenario NAME  --resume RUN_DIR\n")
    if known.arena is not None:
        print("note: --arena is deprecated, use --scenario (short for --env.scenario)", file=sys.stderr)
        if known.scenario is not None and known.scenario != known.arena:
            raise UsageError(f"--arena {known.arena} and --scenario {known.scenario} disagree; "
                             "give --scenario only")
        known.scenario = known.arena
    if known.resume is not None:
        allowed = {"--ppo.total-timesteps", "--ppo.total_timesteps", "--progress", "--no-progress"}
        extra = [a for a in rest if a.startswith("--") and a.split("=")[0] not in allowed]
        if known.preset or known.scenario or extra:
            raise UsageError("--resume takes the run's saved config; only --ppo.total-timesteps "
                             f"may change (got {' '.join([*extra] or ['--preset/--scenario'])})")
        run_dir = Path(known.resume)
        config_path = run_dir / "config.json"
        if not config_path.is_file():
            raise UsageError(f"--resume: {run_dir} is not a run directory (no config.json)")
        try:
            saved = json.loads(config_path.read_text())
            base = from_dict(TrainConfig, saved["config"])
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
            raise UsageError(f"--resume: {config_path} is damaged and cannot be read "
                             f"({type(e).__name__}: {str(e)[:120]})") from None
        cfg = parse_config_options(base, rest)
        return validate(check_model_timestep(cfg)), saved.get("preset", "?"), run_dir
    _peek_physics_dt(rest)
    name = known.preset or default_preset()
    base = preset(name)
    if known.scenario is not None:
        base = dataclasses.replace(base, env=dataclasses.replace(base.env, scenario=known.scenario))
    cfg = parse_config_options(base, rest)
    return validate(check_model_timestep(cfg)), name, None


LOCK_FILE = ".lock"
_locks: dict[str, object] = {}  # resolved run dir -> its open, locked file


def lock_run_dir(run_dir: Path) -> None:
    """Hold an exclusive lock on RUN_DIR/.lock until `unlock_run_dir` or the process ends (the OS
    releases it when a process dies, however it dies). UsageError if another process holds it."""
    import fcntl

    try:
        f = open(run_dir / LOCK_FILE, "a+")
    except OSError as e:
        raise UsageError(f"run_dir {run_dir} is not writable: {e.strerror or e}") from None
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.seek(0)
        holder = f.read().strip() or "another process"
        f.close()
        raise UsageError(f"run_dir {run_dir} is in use by another training ({holder}): wait for "
                         "it to end or pick another --run-dir") from None
    f.seek(0)
    f.truncate()
    f.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
    f.flush()
    _locks[str(run_dir.resolve())] = f


def unlock_run_dir(run_dir: Path) -> None:
    f = _locks.pop(str(run_dir.resolve()), None)
    if f is not None:
        f.close()  # closing the file releases the lock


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
    from mjxnav import quadrotor

    try:
        path = quadrotor.quadrotor_xml_path()
        dt = float(quadrotor.load_model(path).opt.timestep)
    except (FileNotFoundError, ValueError) as e:
        raise UsageError(str(e).splitlines()[0]) from None
    if not np.isclose(dt, physics_dt_s, rtol=1e-9, atol=0):
        raise UsageError(f"env.physics_dt_s must equal the vehicle model's timestep {dt:g} s "
                         f"({path.name}) (got {physics_dt_s!r})")


def _peek_physics_dt(args: list[str]) -> None:
    """Check an `--env.physics-dt-s` option against the model before tyro builds the config."""
    peek = argparse.ArgumentParser(add_help=False)
    peek.add_argument("--env.physics-dt-s", "--env.physics_dt_s", dest="dt", default=None)
    text = peek.parse_known_args(args)[0].dt
    try:
        value = float(text) if text is not None else None
    except ValueError:
        return  # tyro names the bad number
    if value is not None:
        check_physics_dt(value)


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
        from tensorboardX import SummaryWriter

        self.enabled = enabled
        if not enabled:  # another process of a multi-host run writes the logs
            return
        self.path = run_dir / "metrics.jsonl"
        if resume_iteration is not None and self.path.exists():
            # Drop the records a crashed run wrote after its last checkpoint: they are redone.
            kept = [line for line in self.path.read_text().splitlines()
                    if line and json.loads(line)["iteration"] <= resume_iteration]
            ckpt.atomic_write(self.path, "".join(f"{line}\n" for line in kept).encode())
        self.file = self.path.open("a")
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

    def close(self):
        if not self.enabled:
            return
        self.file.close()
        self.tb.close()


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


@dataclasses.dataclass
class Built:
    """What a run needs before anything is written: the environment and the trainer."""

    env: object
    trainer: object


def build(cfg: TrainConfig) -> Built:
    """The environment and the trainer of cfg; a one-line UsageError for what only shows here
    (a physics_dt_s that is not the model's timestep, too many devices)."""
    from mjxnav import ppo
    from mjxnav.env import NavEnv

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
    return Built(env, ppo.make_parallel_train(cfg, env, devices))


def _chunk_summary(metrics: dict) -> dict:
    """Each metric's mean over the chunk's iterations, as a Python float."""
    return {k: float(np.mean(v)) for k, v in metrics.items()}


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


def run(cfg: TrainConfig, run_dir: Path, preset_name: str, resume: bool,
        built: Built | None = None) -> dict:
    """Train (or resume) in run_dir; returns the final summary. See the module docstring."""
    from mjxnav import evaluate

    built = built or build(cfg)
    env, trainer = built.env, built.trainer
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
        print(f"resuming {run_dir} from {found.name} (iteration {start_iteration})", file=sys.stderr)
    else:
        if writer:
            ckpt.atomic_write_json(run_dir / "config.json", meta)
            ckpt.atomic_write_json(run_dir / "meta.json", {
                "versions": ckpt.versions(), "device": ckpt.device_info(),
                "num_devices": trainer.num_devices, "num_processes": jax.process_count(),
                "argv": sys.argv, "started": datetime.datetime.now().isoformat(timespec="seconds")})
        state = trainer.init(key)

    logger = Logger(run_dir, start_iteration if resume else None, enabled=writer)
    progress = Progress(trainer.num_iterations * trainer.steps_per_iteration, cfg.progress)
    chunk_steps = trainer.steps_per_iteration * cfg.iterations_per_chunk
    first_chunk = start_iteration // cfg.iterations_per_chunk
    print(f"training {cfg.env.scenario} ({cfg.env.backend}) for {trainer.num_iterations * trainer.steps_per_iteration:,}"
          f" steps: {cfg.ppo.num_envs} envs x {cfg.ppo.unroll_length} steps x {trainer.num_iterations} "
          f"iterations on {trainer.num_devices} {jax.default_backend()} device(s) -> {run_dir}",
          file=sys.stderr)

    clock = loop.Clock()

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
        """The held-out evaluation of the chunk's policy mean: `evaluate.summarize`'s figures."""
        state = chunk.state
        params = trainer.to_host(state).params if trainer.num_devices > 1 else state.params
        policy = ckpt.Policy(trainer.networks, params, cfg.env, cfg.ppo, str(run_dir))
        results, _ = evaluate.evaluate(policy, (cfg.eval_scenario,), cfg.eval_trials, cfg.eval_seed, env=env)
        return results[cfg.eval_scenario]

    def log(chunk: loop.Chunk, clock: loop.Clock) -> None:
        """One metrics.jsonl / TensorBoard record and the progress line."""
        nonlocal last_metrics
        summary = _chunk_summary(chunk.metrics)
        env_steps = int(chunk.state.env_steps)
        rate = (clock.steady_chunks * chunk_steps / clock.steady_s if clock.steady_s > 0
                else chunk_steps / chunk.seconds)
        record = {"iteration": int(chunk.state.iteration), "env_steps": env_steps,
                  "wall_s": prior["wall_s"] + chunk.wall_s, "steps_per_s": rate, **summary}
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
    results, _ = evaluate.evaluate(policy, (cfg.eval_scenario,), cfg.eval_trials, cfg.eval_seed, env=env)
    if not writer:
        return {}
    ckpt.save_policy(run_dir, params, cfg, {"env_steps": int(state.env_steps), "seed": cfg.seed})
    evaluate.write_results(run_dir / "eval", results, policy, cfg.eval_trials, cfg.eval_seed, True)
    final = results[cfg.eval_scenario]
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
        "eval": {"scenario": cfg.eval_scenario, "trials": cfg.eval_trials, **final},
        "total_wall_s": prior["wall_s"] + clock.elapsed(),
    }
    ckpt.atomic_write_json(run_dir / "summary.json", summary)
    lo, hi = final["success_ci95"]
    print(f"final evaluation, {cfg.eval_scenario}, {cfg.eval_trials} held-out trials: success "
          f"{100 * final['success_rate']:.0f} % [95 % CI {100 * lo:.0f}-{100 * hi:.0f}], collision "
          f"{100 * final['collision_rate']:.0f} %, timeout {100 * final['timeout_rate']:.0f} %"
          f" ({summary['total_wall_s']:.0f} s)")
    print(f"policy: {run_dir / ckpt.POLICY_JSON}")
    return summary


def main(argv: list[str] | None = None) -> int:
    run_dir, locked = None, False
    try:
        cfg, preset_name, resume_dir = parse_args(argv)
        if cfg.distributed:
            jax.distributed.initialize()
        built = build(cfg)  # every check that needs the model, before anything is written
        writer = jax.process_index() == 0
        if resume_dir is not None:
            run_dir = resume_dir
            if writer:
                lock_run_dir(run_dir)
                locked = True
                _check_writable(run_dir / ckpt.CHECKPOINT_DIR, "checkpoint folder")
        else:
            run_dir = prepare_run_dir(cfg, preset_name, lock=writer)
            locked = writer
        run(cfg, run_dir, preset_name, resume=resume_dir is not None, built=built)
    except (UsageError, ckpt.CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except FloatingPointError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_NAN
    except OSError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        if run_dir is None:
            print("\ninterrupted before the run started; nothing was written", file=sys.stderr)
        else:
            print(f"\ninterrupted; resume with --resume {run_dir} from the last checkpoint",
                  file=sys.stderr)
        return 130
    finally:
        if locked:
            unlock_run_dir(run_dir)
    return 0


if __name__ == "__main__":
    sys.exit(main())
