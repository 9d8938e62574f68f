"""The ppo, members, encoders and brax sections: mjxnav's PPO end to end per preset; N sweep
members of E envs each in one vmapped program against one run of N * E envs; the conv LiDAR
encoder against the MLP; brax's PPO on the same NavEnv at matched settings beside mjxnav's."""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
import statistics
import time
from typing import Any

import jax
import jax.numpy as jnp

from benchmarks.brax_compat import brax_wrap_env_fn, device_put_replicated_shim
from benchmarks.harness import Clock, Settings, fmt_rate, guarded, log, skipped
from benchmarks.report import Report
from mjxnav.config import ConfigError, TrainConfig, preset, to_dict
from mjxnav.config import validate as validate_config
from mjxnav.task.env import NavEnv


def training_configs(settings: Settings, brax_matched: bool = False) -> list[tuple[str, TrainConfig, dict]]:
    """(preset, TrainConfig, overrides) of the ppo and brax sections.

    Overrides: --quick shrinks every preset (16 envs, unroll 8, 2 epochs, up to 2 minibatches,
    1 iteration per chunk); without an accelerator num_envs is capped at 256 and
    iterations_per_chunk at 2; a backend not in settings.backends becomes the first listed;
    with `brax_matched`, a privileged critic is turned off (brax's PPO gives its value network
    the policy's observation) and the LiDAR encoder is the MLP's (brax's networks are MLPs).
    Each override is recorded by its dotted field name.
    """
    configs = []
    for name in settings.presets:
        cfg = preset(name)
        ppo_over: dict[str, Any] = {}
        top_over: dict[str, Any] = {}
        if settings.quick:
            ppo_over = {"num_envs": 16, "unroll_length": 8, "num_epochs": 2,
                            "num_minibatches": min(cfg.ppo.num_minibatches, 2)}
            top_over = {"iterations_per_chunk": 1}
        elif settings.cpu_scaled:
            if cfg.ppo.num_envs > 256:
                ppo_over["num_envs"] = 256
            if cfg.iterations_per_chunk > 2:
                top_over["iterations_per_chunk"] = 2
        if brax_matched and cfg.ppo.privileged_critic:
            ppo_over["privileged_critic"] = False
        if brax_matched and cfg.ppo.lidar_encoder != "mlp":
            ppo_over["lidar_encoder"] = "mlp"
        env = cfg.env
        env_over = {}
        if env.backend not in settings.backends:
            env_over["backend"] = settings.backends[0]
            env = dataclasses.replace(env, backend=settings.backends[0])
        cfg = dataclasses.replace(cfg, env=env, ppo=dataclasses.replace(cfg.ppo, **ppo_over),
                                  **top_over)
        validate_config(cfg)
        overrides = {**{f"ppo.{k}": v for k, v in ppo_over.items()},
                     **{f"env.{k}": v for k, v in env_over.items()}, **top_over}
        configs.append((name, cfg, overrides))
    return configs


def measure_mjxnav_training(cfg: TrainConfig, settings: Settings, clock: Clock) -> dict:
    """ppo.make_train on NavEnv: init, the first train_chunk (compile + run), steady chunks."""
    from mjxnav.learn import ppo

    t = time.perf_counter()
    trainer = ppo.make_train(cfg, NavEnv(cfg.env))
    state = jax.block_until_ready(trainer.init(jax.random.PRNGKey(cfg.seed)))
    init_s = time.perf_counter() - t
    t = time.perf_counter()
    state, metrics = jax.block_until_ready(trainer.train_chunk(state))
    first_s = time.perf_counter() - t
    nan = float(jnp.sum(metrics["nan"]))
    chunk_s = []
    for i in range(settings.train_chunks):
        if i > 0 and clock.late():
            break
        t = time.perf_counter()
        state, metrics = jax.block_until_ready(trainer.train_chunk(state))
        chunk_s.append(time.perf_counter() - t)
        nan += float(jnp.sum(metrics["nan"]))
    steps_per_chunk = trainer.steps_per_iteration * cfg.iterations_per_chunk
    median = statistics.median(chunk_s)
    return {
        "status": "ok",
        "steps_per_iteration": trainer.steps_per_iteration,
        "steps_per_chunk": steps_per_chunk,
        "init_s": init_s,
        "first_chunk_s": first_s,
        "compile_s": first_s - median,
        "chunk_s_all": chunk_s,
        "chunk_s_median": median,
        "steps_per_s": steps_per_chunk / median,
        "steps_per_s_min": steps_per_chunk / max(chunk_s),
        "steps_per_s_max": steps_per_chunk / min(chunk_s),
        "nan_iterations": nan,
    }


def ppo_section(settings: Settings, clock: Clock, report: Report, key: jax.Array) -> dict:
    """mjxnav's PPO end to end per preset: compile (first chunk) and steady-state steps/s."""
    out = {"what": "ppo.make_train(config, NavEnv(config.env)); compile_s = first train_chunk "
                   "call - median steady chunk; steps/s = steps per chunk / median chunk time",
           "presets": {}}
    report.data["sections"]["ppo"] = out
    for name, cfg, overrides in training_configs(settings):
        label = f"ppo {name}"
        if clock.late():
            record = skipped("time budget")
        else:
            record = guarded(clock, label, measure_mjxnav_training, cfg, settings, clock)
        out["presets"][name] = {"overrides": overrides, "config": to_dict(cfg), **record}
        if record["status"] == "ok":
            log(clock, f"{label}: {fmt_rate(record['steps_per_s'])} steps/s, first chunk "
                       f"{record['first_chunk_s']:.1f} s (compile ~{record['compile_s']:.1f} s)"
                       + (f", overrides {overrides}" if overrides else ""))
        report.save(clock)
    return out


def _timed_chunks(chunk_fn, state, settings: Settings, clock: Clock):
    """(first call s, steady chunk times s, final state) of a donating chunk function."""
    t = time.perf_counter()
    state, _ = jax.block_until_ready(chunk_fn(state))
    first_s = time.perf_counter() - t
    chunk_s = []
    for i in range(settings.train_chunks):
        if i > 0 and clock.late():
            break
        t = time.perf_counter()
        state, _ = jax.block_until_ready(chunk_fn(state))
        chunk_s.append(time.perf_counter() - t)
    return first_s, chunk_s, state


def measure_members(cfg: TrainConfig, members: int, envs: int, settings: Settings,
                    clock: Clock) -> dict:
    """`members` trainers of `envs` envs each in one `jax.vmap(Trainer.chunk)` (as
    `mjxnav.sweep` runs them: every member its own seed and Hyperparams), then one trainer of
    members * envs envs (`train_chunk`); env steps/s over all environments of each."""
    from mjxnav.learn import ppo

    split = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, num_envs=envs))
    trainer = ppo.make_train(split, NavEnv(split.env))
    keys = jnp.stack([jax.random.PRNGKey(cfg.seed + i) for i in range(members)])
    hyper = jax.tree.map(lambda *xs: jnp.stack(xs), *[ppo.Hyperparams.create(split.ppo)] * members)
    state = jax.block_until_ready(jax.jit(jax.vmap(trainer.init))(keys, hyper))
    vmapped = jax.jit(jax.vmap(trainer.chunk), donate_argnums=0)
    first_m, chunks_m, state = _timed_chunks(vmapped, state, settings, clock)
    del state
    steps_m = trainer.steps_per_iteration * cfg.iterations_per_chunk * members

    whole = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, num_envs=members * envs))
    single = ppo.make_train(whole, NavEnv(whole.env))
    state = jax.block_until_ready(single.init(jax.random.PRNGKey(cfg.seed)))
    first_s, chunks_s, state = _timed_chunks(single.train_chunk, state, settings, clock)
    del state
    steps_s = single.steps_per_iteration * cfg.iterations_per_chunk
    rate_m = steps_m / statistics.median(chunks_m)
    rate_s = steps_s / statistics.median(chunks_s)
    return {
        "status": "ok", "members": members, "envs_per_member": envs,
        "members_steps_per_s": rate_m, "members_compile_s": first_m - statistics.median(chunks_m),
        "members_chunk_s_all": chunks_m,
        "single_steps_per_s": rate_s, "single_compile_s": first_s - statistics.median(chunks_s),
        "single_chunk_s_all": chunks_s,
        "ratio_members_over_single": rate_m / rate_s,
        "sgd_steps_per_iteration_each": cfg.ppo.num_minibatches * cfg.ppo.num_epochs,
        "samples_per_minibatch": {"member": envs * cfg.ppo.unroll_length // cfg.ppo.num_minibatches,
                                  "single": members * envs * cfg.ppo.unroll_length // cfg.ppo.num_minibatches},
    }


def members_section(settings: Settings, clock: Clock, report: Report, key: jax.Array) -> dict:
    """What N members x E envs (a sweep) cost against one run of N * E envs, on the first
    preset: both take the same env steps per chunk and the same SGD steps per iteration; the
    members' minibatches are N times smaller, and each member has its own parameters."""
    name, cfg, overrides = training_configs(settings)[0]
    out = {"what": "jax.vmap(Trainer.chunk) over N members of E envs each (mjxnav.sweep's "
                   "program) vs Trainer.train_chunk of one run of N * E envs; env steps/s over "
                   "all environments, from the median steady chunk; compile_s = first call - "
                   "median chunk",
           "preset": name, "overrides": overrides, "config": to_dict(cfg), "points": []}
    report.data["sections"]["members"] = out
    for members, envs in settings.member_splits:
        label = f"members {members} x {envs}"
        if clock.late():
            record = skipped("time budget")
        else:
            record = guarded(clock, label, measure_members, cfg, members, envs, settings, clock)
        out["points"].append({"members": members, "envs_per_member": envs, **record})
        if record["status"] == "ok":
            log(clock, f"{label}: {fmt_rate(record['members_steps_per_s'])} steps/s against "
                       f"{fmt_rate(record['single_steps_per_s'])} for one run of "
                       f"{members * envs} envs (x{record['ratio_members_over_single']:.2f})")
        report.save(clock)
    return out


ENCODERS = ("mlp", "conv", "minpool", "convpool")
"""`PPOConfig.lidar_encoder` values the encoders section times, the default first."""


def encoders_section(settings: Settings, clock: Clock, report: Report, key: jax.Array) -> dict:
    """What the conv LiDAR encoder (`ppo.lidar_encoder="conv"`, its default stack), the
    min-pool one ("minpool", its default sectors) and both ("convpool") cost against the MLP,
    on the first preset:
    the same `measure_mjxnav_training` of each, one after the other in this process; ratio =
    encoder steps/s / mlp steps/s."""
    name, cfg, overrides = training_configs(settings)[0]
    out = {"what": "ppo.make_train with ppo.lidar_encoder = mlp, then conv (conv_channels, "
                   "conv_kernels, conv_strides as recorded), then minpool (pool_beams as "
                   "recorded), then convpool (both); steps/s = steps per chunk / median steady chunk time; ratio = "
                   "encoder / mlp",
           "preset": name, "overrides": overrides, "encoders": {}}
    report.data["sections"]["encoders"] = out
    for encoder in ENCODERS:
        variant = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, lidar_encoder=encoder))
        label = f"encoder {encoder}"
        if clock.late():
            record = skipped("time budget")
        else:
            record = guarded(clock, label, measure_mjxnav_training, variant, settings, clock)
        out["encoders"][encoder] = {"config": to_dict(variant), **record}
        if record["status"] == "ok":
            log(clock, f"{label}: {fmt_rate(record['steps_per_s'])} steps/s, compile "
                       f"~{record['compile_s']:.1f} s")
        report.save(clock)
    mlp = out["encoders"]["mlp"]
    for encoder in ENCODERS[1:]:
        other = out["encoders"][encoder]
        out[f"ratio_{encoder}_over_mlp"] = (other["steps_per_s"] / mlp["steps_per_s"]
                                            if mlp["status"] == other["status"] == "ok" else None)
    report.save(clock)
    return out


def brax_train_kwargs(cfg: TrainConfig, epochs: int) -> dict:
    """brax ppo.train arguments matching cfg, running `epochs` training epochs of
    cfg.iterations_per_chunk PPO iterations each (one epoch is brax's unit between progress
    callbacks). batch_size = num_envs / num_minibatches sequences of unroll_length, so that
    one brax training step collects exactly one mjxnav iteration's batch and splits it into
    the same minibatches; num_updates_per_batch = num_epochs."""
    import flax.linen as nn
    from brax.training.agents.ppo import networks as brax_networks

    ppo = cfg.ppo
    if ppo.privileged_critic:
        raise ConfigError("ppo.privileged_critic must be false for brax's matched run: brax's "
                          "value network reads the policy's observation")
    if ppo.lidar_encoder != "mlp":
        raise ConfigError(f"ppo.lidar_encoder must be mlp for brax's matched run: brax's "
                          f"make_ppo_networks has MLPs only (got {ppo.lidar_encoder!r})")
    steps_per_epoch = ppo.num_envs * ppo.unroll_length * cfg.iterations_per_chunk
    return {
        "num_timesteps": epochs * steps_per_epoch,
        "num_evals": epochs + 1,  # brax runs num_evals - 1 training epochs
        "run_evals": False,
        "num_eval_envs": 1,
        "max_devices_per_host": 1,
        "wrap_env": True,
        "wrap_env_fn": brax_wrap_env_fn,
        "episode_length": cfg.env.episode_steps,
        "action_repeat": 1,
        "num_envs": ppo.num_envs,
        "unroll_length": ppo.unroll_length,
        "batch_size": ppo.num_envs // ppo.num_minibatches,
        "num_minibatches": ppo.num_minibatches,
        "num_updates_per_batch": ppo.num_epochs,
        "learning_rate": ppo.learning_rate,
        "entropy_cost": ppo.entropy_coef,
        "discounting": ppo.gamma,
        "gae_lambda": ppo.gae_lambda,
        "clipping_epsilon": ppo.clip_epsilon,
        "max_grad_norm": ppo.max_grad_norm if ppo.max_grad_norm > 0 else None,
        "normalize_advantage": ppo.normalize_advantages,
        "vf_loss_coefficient": ppo.value_coef,
        "normalize_observations": False,
        "reward_scaling": 1.0,
        "network_factory": functools.partial(
            brax_networks.make_ppo_networks,
            policy_hidden_layer_sizes=tuple(ppo.hidden_sizes),
            value_hidden_layer_sizes=tuple(ppo.hidden_sizes),
            activation=nn.leaky_relu),
        "seed": cfg.seed,
        "save_checkpoint_path": None,
    }


def measure_brax_training(cfg: TrainConfig, settings: Settings) -> dict:
    """brax ppo.train on NavEnv, timed by brax's own per-epoch wall time (its
    `training/walltime` increments) and by host timestamps of its progress callbacks.

    With jax's own device_put_replicated (jax < 0.10) brax compiles its pmapped training
    epoch on the first call and again on the second (seen with brax's own `fast` env too: the
    replicated state's sharding differs from the one the epoch returns; `replicate_to_devices`
    avoids it). So the first two epochs are set apart either way, and `train_chunks` steady
    epochs follow them.
    """
    from brax.training.agents.ppo import train as brax_ppo

    epochs = 2 + settings.train_chunks
    kwargs = brax_train_kwargs(cfg, epochs)
    stamps: list[tuple[float, int, float, float]] = []

    def progress(step, metrics):
        stamps.append((time.perf_counter(), int(step), float(metrics.get("training/sps", math.nan)),
                       float(metrics.get("training/walltime", math.nan))))

    env = NavEnv(cfg.env)
    with device_put_replicated_shim() as shimmed:
        t0 = time.perf_counter()
        brax_ppo.train(env, progress_fn=progress, **kwargs)
        total_s = time.perf_counter() - t0
    if len(stamps) != epochs:
        raise RuntimeError(f"expected {epochs} brax progress callbacks, got {len(stamps)}")
    walltimes = [s[3] for s in stamps]
    epoch_s = [walltimes[0]] + [b - a for a, b in itertools.pairwise(walltimes)]
    host_s = [b[0] - a[0] for a, b in itertools.pairwise(stamps[1:])]
    steady = epoch_s[2:]
    steps_per_epoch = kwargs["num_timesteps"] // epochs
    median = statistics.median(steady)
    return {
        "status": "ok",
        "shim_device_put_replicated": shimmed,
        "steps_per_epoch": steps_per_epoch,
        "env_steps_done": stamps[-1][1],
        "total_s": total_s,
        "setup_s": stamps[0][0] - t0 - epoch_s[0],
        "first_epoch_s": epoch_s[0],
        "second_epoch_s": epoch_s[1],
        "compile_s": epoch_s[0] + epoch_s[1] - 2 * median,
        "epoch_s_all": steady,
        "epoch_s_median": median,
        "steps_per_s": steps_per_epoch / median,
        "steps_per_s_min": steps_per_epoch / max(steady),
        "steps_per_s_max": steps_per_epoch / min(steady),
        "steps_per_s_host": steps_per_epoch / statistics.median(host_s),
        "brax_reported_sps": [s[2] for s in stamps[2:]],
        "matched_settings": {k: v for k, v in kwargs.items()
                             if k not in ("network_factory", "wrap_env_fn")},
        "networks": f"make_ppo_networks(policy/value hidden {tuple(cfg.ppo.hidden_sizes)}, "
                    "activation leaky_relu), tanh-normal policy",
    }


def brax_section(settings: Settings, clock: Clock, report: Report, key: jax.Array) -> dict:
    """brax's PPO on the same NavEnv beside mjxnav's, per preset; ratio = mjxnav / brax."""
    out = {"what": "brax.training.agents.ppo.train on NavEnv (VmapWrapper + BraxEpisodeInfo, "
                   "no auto-reset wrapper), matched settings; steps/s = steps per epoch / "
                   "median steady epoch time (brax's training/walltime increments; the first "
                   "two epochs compile); compile_s = first + second epoch - 2 x median steady",
           "presets": {}}
    report.data["sections"]["brax"] = out
    ours = report.data["sections"].get("ppo", {}).get("presets", {})
    for name, cfg, overrides in training_configs(settings, brax_matched=True):
        label = f"brax {name}"
        if clock.late():
            record = skipped("time budget")
        else:
            record = guarded(clock, label, measure_brax_training, cfg, settings)
        mine = ours.get(name, {})
        if mine.get("overrides", overrides) != overrides and record["status"] == "ok":
            # The ppo section ran the preset as it is (a privileged critic); time mjxnav on
            # brax's matched config as well, so that the ratio compares the same networks.
            mine = guarded(clock, f"ppo {name} (brax-matched)", measure_mjxnav_training, cfg,
                           settings, clock)
            record["mjxnav_matched"] = mine
        mine_sps = mine.get("steps_per_s") if mine.get("status") == "ok" else None
        brax_sps = record.get("steps_per_s")
        record["mjxnav_steps_per_s"] = mine_sps
        record["ratio_mjxnav_over_brax"] = (mine_sps / brax_sps if mine_sps and brax_sps else None)
        out["presets"][name] = {"overrides": overrides, **record}
        if record["status"] == "ok":
            ratio = record["ratio_mjxnav_over_brax"]
            log(clock, f"{label}: {fmt_rate(brax_sps)} steps/s, first epoch "
                       f"{record['first_epoch_s']:.1f} s"
                       + (f", mjxnav/brax = {ratio:.2f}" if ratio else ""))
        report.save(clock)
    return out
