"""The scaling section: the LiDAR scan and the full env step as obstacle slots and beams grow."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.harness import (Clock, Settings, env_config, fmt_rate, guarded, log, make_env,
                                measure, measure_env_step, skipped)
from benchmarks.report import Report, env_point
from mjxnav.sim import arena
from mjxnav.sim import lidar
from mjxnav.config import ArenaConfig, LidarConfig


def synthetic_layouts(key: jax.Array, num_envs: int, num_walls: int, num_cylinders: int,
                      valid: bool = True) -> arena.Layout:
    """num_envs random layouts with num_walls boxes and num_cylinders cylinders, all `valid`,
    scattered over a 12 m x 12 m square (cost of a scan does not depend on where they are)."""
    ks = jax.random.split(key, 6)
    w, c, n = num_walls, num_cylinders, num_envs

    def u(k, shape, lo, hi):
        return jax.random.uniform(k, shape, minval=lo, maxval=hi)

    return arena.Layout(
        wall_center=u(ks[0], (n, w, 2), -6.0, 6.0),
        wall_half=u(ks[1], (n, w, 2), 0.1, 2.0),
        wall_yaw=u(ks[2], (n, w), -np.pi, np.pi),
        wall_valid=jnp.full((n, w), valid),
        cyl_center=u(ks[3], (n, c, 2), -6.0, 6.0),
        cyl_radius=jnp.full((n, c), 0.3),
        cyl_valid=jnp.full((n, c), valid), cyl_velocity=jnp.zeros((n, c, 2)),
        start=jnp.zeros((n, 2)), start_yaw=jnp.zeros((n,)), goal=jnp.ones((n, 2)),
        bounds=jnp.tile(jnp.array([[-6.0, -6.0], [6.0, 6.0]]), (n, 1, 1)),
        gap=jnp.zeros((n, 3)), has_gap=jnp.zeros((n,), bool),
    )


def measure_scan(layouts: arena.Layout, num_beams: int, settings: Settings, key: jax.Array) -> dict:
    """lidar.scan vmapped over layouts at random poses; the pose drifts with each result."""
    n = layouts.wall_valid.shape[0]
    cfg = LidarConfig(num_beams=num_beams)
    k_xy, k_yaw = jax.random.split(key)
    xy = jax.random.uniform(k_xy, (n, 2), minval=-5.0, maxval=5.0)
    yaw = jax.random.uniform(k_yaw, (n,), minval=-np.pi, maxval=np.pi)
    scan = jax.vmap(lambda lay, p, y: lidar.scan(lay, p, y, cfg))

    def body(carry, _):
        layout, p, y = carry
        ranges = scan(layout, p, y)
        return layout, p + 1e-6 * ranges[:, :2], y + 0.01

    return measure(body, (layouts, xy, yaw), None, n, settings)


def _split_slots(total: int) -> tuple[int, int]:
    """(walls, cylinders) of `total` env obstacle slots: at least 6 walls and 2 cylinders."""
    walls = max(6, total // 2)
    return walls, total - walls


def scan_accepts_zero_slots(num_beams: int) -> str | None:
    """None if lidar.scan traces on a layout with zero-size wall and cylinder arrays, else the
    error it raises (it reduces over the primitive axis with jnp.min, which has no identity)."""
    layout = jax.tree.map(lambda x: x[0], synthetic_layouts(jax.random.PRNGKey(0), 1, 0, 0))
    try:
        jax.eval_shape(lambda lay: lidar.scan(lay, jnp.zeros(2), jnp.zeros(()),
                                              LidarConfig(num_beams=num_beams)), layout)
    except Exception as e:  # noqa: BLE001 - the message is the record
        return f"{type(e).__name__}: {e}"
    return None


def scaling_section(settings: Settings, clock: Clock, report: Report, key: jax.Array) -> dict:
    """LiDAR and full env step cost against obstacle slots and beams.

    Env-step rows run rigid first (the cheaper compile), largest scene first; the default
    scene (8 + 8 slots, 417 beams) is taken from the env section when it measured it.
    """
    n = settings.scaling_num_envs
    out = {"what": "lidar.scan and NavEnv.step vs obstacle slots (walls + cylinders) and beams",
           "num_envs": n, "lidar": [], "env_step": []}
    report.data["sections"]["scaling"] = out
    k_lidar, k_env = jax.random.split(key)
    for prims in settings.lidar_primitives:
        for beams in settings.beams:
            label = f"scaling lidar {prims} primitives {beams} beams"
            row = {"primitives": prims, "beams": beams}
            walls, cyls = prims // 2, prims - prims // 2
            if prims == 0:
                error = scan_accepts_zero_slots(beams)
                if error is None:
                    row["slots"] = "0 walls + 0 cylinders (zero-size arrays)"
                else:
                    # The floor of the kernel: one wall and one cylinder slot, both parked.
                    walls, cyls = 1, 1
                    row["zero_size_error"] = error
                    row["slots"] = "1 wall + 1 cylinder, both invalid (parked)"
            else:
                row["slots"] = f"{walls} walls + {cyls} cylinders, all valid"
            if clock.late():
                record = skipped("time budget")
            else:
                layouts = synthetic_layouts(k_lidar, n, walls, cyls, valid=prims > 0)
                record = guarded(clock, label, measure_scan, layouts, beams, settings, k_lidar)
            if record["status"] == "ok":
                record["beam_primitive_tests_per_s"] = (
                    record["env_steps_per_s"] * beams * max(prims, 1))
                log(clock, f"{label}: {fmt_rate(record['env_steps_per_s'])} scans/s")
            out["lidar"].append({**row, **record})
            report.save(clock)

    default_slots = ArenaConfig().max_walls + ArenaConfig().max_cylinders
    env_rows = [(p, 417) for p in sorted(settings.env_primitives, reverse=True)]
    if default_slots in settings.env_primitives:
        env_rows += [(default_slots, b) for b in settings.beams if b != 417]
    if 0 in settings.lidar_primitives:
        out["env_step"].append({"primitives": 0, "status": "not applicable", "reason":
            "ArenaConfig needs >= 6 wall slots (enclosure + interior wall) and >= 2 cylinder "
            "slots; the lidar rows give the 0-primitive floor"})
    for backend in [b for b in ("rigid", "mjx") if b in settings.backends]:
        for prims, beams in env_rows:
            walls, cyls = _split_slots(prims)
            arena_cfg = ArenaConfig(
                max_walls=walls, max_cylinders=cyls,
                random_num_cylinders=min(ArenaConfig().random_num_cylinders, cyls))
            config = env_config(backend, arena_cfg, beams)
            row = {"backend": backend, "primitives": prims, "beams": beams,
                   "slots": f"{walls} walls + {cyls} cylinders",
                   "random_num_cylinders": arena_cfg.random_num_cylinders}
            label = f"scaling env {backend} {prims} slots {beams} beams"
            reused = env_point(report, backend, n, config)
            if reused is not None:
                record = {**reused, "reused_from": "env section (same configuration and num_envs)"}
            elif clock.late():
                record = skipped("time budget")
            else:
                record = guarded(clock, label, measure_env_step, make_env(config), n, settings,
                                  k_env)
            if record["status"] == "ok":
                log(clock, f"{label}: {fmt_rate(record['env_steps_per_s'])} env steps/s")
            out["env_step"].append({**row, **record})
            report.save(clock)
    return out
