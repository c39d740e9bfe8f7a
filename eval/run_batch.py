"""Closed-loop evaluation of an IR-SIM world YAML in MJX, the episodes batched.

    python eval/run_batch.py world=../shared/anchors/irsim_worlds/dyna_non_obs/env.yaml \
        route=../shared/anchors/irsim_worlds/dyna_non_obs/reference_planner.yaml \
        planner=mfneupan episodes=1000
    python eval/run_batch.py world=random_dynamic planner=neupan episodes=64 batch=32

The same world YAMLs, planner configs, episode rules and per-episode JSON keys as
``eval/run_irsim.py`` (:mod:`mfneupan_jax.sim.mjx_world`): writes a JSON
{"episodes", "summary", "settings"}, a CSV and a PNG beside it, and prints a table;
``eval/compare_runs.py`` compares it with an IR-SIM run (as distributions: a seed draws a
different scene in each simulator). Episodes run ``batch`` at a time (a slot whose episode ends
takes the next seed), about ``chunk`` per compiled call (one progress-bar update each), each
local device running its share of the chunk's queue on its own (``shard_map``). A CPU host
gets one device per core (``--xla_force_host_platform_device_count``, set below before jax is
imported; ``MFNEUPAN_SHARD_DEVICES=N`` for ``N``, an explicit ``XLA_FLAGS`` wins). Relative paths
are resolved against the directory you launched from.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
from mfneupan_jax import cli  # noqa: E402 - XLA reads its flags at the first computation

cli.host_devices_per_core()  # one device per core, and the thread pool they need

import csv  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import math  # noqa: E402
import pathlib  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import hydra  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from hydra.utils import get_original_cwd  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402
from tqdm import tqdm  # noqa: E402

from mfneupan_jax import sim  # noqa: E402

log = logging.getLogger(__name__)
ROOT = pathlib.Path(__file__).resolve().parents[1]


def _abs(path: str) -> pathlib.Path:
    p = pathlib.Path(path).expanduser()
    return p if p.is_absolute() else pathlib.Path(get_original_cwd()) / p


def run(world, route, name: str, planner_cfg: dict, robot_cfg: dict, seeds: list[int], batch: int,
        max_steps: int, arrive_threshold: float, devices: int | None = None,
        record_trajectory: bool = False, progress_bar: bool = True, chunk: int = 128,
        on_chunk=None) -> dict:
    """Runs ``seeds`` through ``batch`` slots, about ``chunk`` episodes per compiled call
    -> ``{"episodes", "summary", "timing"}``. ``on_chunk(episodes)``: called with each chunk's
    episode dicts as they come (``eval/paper_tables.py``'s progress)."""
    import jax  # noqa: PLC0415
    import jax.numpy as jnp  # noqa: PLC0415
    import numpy as np  # noqa: PLC0415
    from jax.sharding import Mesh  # noqa: PLC0415

    from mfneupan_jax.sim import mjx_world, worlds  # noqa: PLC0415
    from mfneupan_jax.sim.metrics import _polyline_length  # noqa: PLC0415

    spec = worlds.load_world(world)
    goal = None if spec.robot_goal is None else np.asarray(spec.robot_goal, np.float64)
    full = sim.build_route(np.asarray(spec.robot_start, np.float64), goal, route)
    bp = mjx_world.batch_planner(name, planner_cfg, robot_cfg)
    devs = jax.local_devices()[: devices or None]
    if devices is None:  # all local devices that the slots divide among evenly
        devs = devs[: max(n for n in range(1, len(devs) + 1) if batch % n == 0)]
    elif batch % len(devs):
        raise ValueError(f"batch={batch} must be a multiple of the {len(devs)} devices it is sharded over")
    mesh = Mesh(np.array(devs), ("batch",)) if len(devs) > 1 else None
    runner = mjx_world.make_batch_runner(spec, bp, full.waypoints, full.curve_style, full.min_radius,
                                         max_steps, arrive_threshold, record_trajectory, slots=batch,
                                         mesh=mesh)
    # equal chunks, a multiple of the devices (one compiled program; few padded episodes)
    n_chunks = max(1, math.ceil(len(seeds) / max(int(chunk), 1)))
    size = math.ceil(math.ceil(len(seeds) / n_chunks) / len(devs)) * len(devs)
    chunks = [seeds[i:i + size] for i in range(0, len(seeds), size)]
    bar = tqdm(total=len(seeds), unit="ep", disable=not progress_bar,
               desc=f"{sim.world_tag(world)}/{name} (compiling...)")
    episodes, run_s, compile_s, slot_steps = [], 0.0, None, 0
    for part in chunks:
        pad = part + [part[-1]] * (size - len(part))
        keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(pad))
        t0 = time.perf_counter()
        res = jax.block_until_ready(runner(keys))
        dt = time.perf_counter() - t0
        if compile_s is None:
            compile_s = dt
            bar.set_description(f"{sim.world_tag(world)}/{name} ({len(devs)} device{'s' * (len(devs) > 1)})")
        else:
            run_s += dt
            slot_steps += int(np.sum(np.asarray(res.steps)))
        eps = mjx_world.episode_dicts(res, pad, arrive_threshold, _polyline_length(full.waypoints),
                                      record_trajectory, full.waypoints)[: len(part)]
        episodes += eps
        if on_chunk is not None:
            on_chunk(eps)
        bar.update(len(part))
        bar.set_postfix(ok=sum(e["success"] for e in episodes), coll=sum(e["collision"] for e in episodes))
    bar.close()
    if record_trajectory and episodes:
        scene = jax.jit(worlds.sample_scene, static_argnums=1)(jax.random.PRNGKey(episodes[0]["seed"]), spec)
        episodes[0]["obstacles"] = worlds.outlines(spec, scene)
    timing = {
        "first_chunk_s": compile_s,
        "note": "the first chunk includes tracing and compilation; the rate excludes it",
        "scene_steps_per_s": (slot_steps / run_s) if run_s > 0 else None,
        "chunks": len(chunks), "chunk_episodes": size, "devices": len(devs), "batch": batch,
    }
    return {"episodes": episodes, "summary": sim.summarize(episodes), "timing": timing}


def _settings(raw, world, route, name, seeds, planner_cfg) -> dict:
    import jax  # noqa: PLC0415

    return {
        "simulator": "mjx", "world": str(world), "route": str(route) if route else None,
        "controller": name, "seeds": seeds, "batch": int(raw["batch"]), "chunk": int(raw["chunk"]),
        "max_steps": int(raw["max_steps"]), "arrive_threshold": float(raw["arrive_threshold"]),
        "planner": planner_cfg, "robot": raw["robot"], "versions": sim.versions(),
        "machine": platform.machine(), "cpu": sim.cpu_name(), "xla_flags": os.environ.get("XLA_FLAGS"),
        "backend": jax.default_backend(),
    }


def _suite(raw: dict, name: str) -> list:
    """``suite=``: every world of the suite with its route and episode count (``seed_start`` on),
    one JSON of cells as ``eval/run_suite.py`` writes it, a CSV and a Markdown table."""
    suite = raw["suite"]
    unknown = sorted(set(suite.get("only") or []) - {w["name"] for w in suite["worlds"]})
    if unknown:
        raise ValueError(f"suite.only names unknown worlds {unknown}")
    worlds = [w for w in suite["worlds"] if not suite.get("only") or w["name"] in suite["only"]]
    out = _abs(raw["out"]) if raw["out"] else pathlib.Path(HydraConfig.get().runtime.output_dir) / (
        f"batch_suite_{suite['name']}_{name}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    keep = sim.overridden_keys(HydraConfig.get().overrides.task)
    rows = []
    for w in worlds:
        world = sim.resolve_world(ROOT / w["world"] if not pathlib.Path(w["world"]).is_absolute()
                                  else w["world"], ROOT / "configs" / "worlds")
        route_path = (ROOT / w["route"]) if w.get("route") else None
        route = sim.load_route(route_path) if route_path else None
        seeds = list(range(int(raw["seed_start"]), int(raw["seed_start"]) + int(w.get("episodes", 1))))
        pcfg = sim.with_route_settings(raw["planner"], route_path, keep=keep)
        report = run(world, route, name, pcfg, raw["robot"], seeds, int(raw["batch"]), int(raw["max_steps"]),
                     float(raw["arrive_threshold"]), raw["devices"], False, bool(raw["progress_bar"]),
                     int(raw["chunk"]))
        rows.append({"world": w["name"], "planner": name, "seeds": seeds, "summary": report["summary"],
                     "episodes": report["episodes"], "timing": report["timing"],
                     "settings": _settings(raw, world, route_path, name, seeds, pcfg)})
    out.write_text(json.dumps({"suite": suite, "simulator": "mjx", "max_steps": int(raw["max_steps"]),
                               "cells": rows, "versions": sim.versions(), "cpu": sim.cpu_name()}, indent=1))
    head = ["world", "planner", "success", "episodes", "success_ci95_low", "success_ci95_high",
            "collision", "timeout", "path_m_median_of_successes"]
    lines = ["| world | planner | success (95% CI) | collision | timeout | path m (median, successes) |",
             "|---|---|---|---|---|---|"]
    with open(out.with_suffix(".csv"), "w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(head)
        for r in rows:
            s = r["summary"]
            ci = s.get("success_rate_ci95") or [None, None]
            path = s.get("path_length_m_median_of_successes")
            wr.writerow([r["world"], name, s["success"], s["episodes"], ci[0], ci[1], s["collision"],
                         s["timeout"], path])
            ci_txt = f" ({ci[0]:.2f}-{ci[1]:.2f})" if ci[0] is not None else ""
            lines.append(f"| {r['world']} | {name} | {s['success']}/{s['episodes']}{ci_txt} | {s['collision']} "
                         f"| {s['timeout']} | {'-' if path is None else f'{path:.2f}'} |")
    table = "\n".join(lines)
    out.with_suffix(".md").write_text(table + "\n")
    print(table)
    print(f"wrote {out} (+ .csv, .md)")
    return rows


@hydra.main(version_base=None, config_path="../configs", config_name="run_batch")
@cli.user_errors
def main(cfg: DictConfig) -> dict:
    cli.setup()
    raw = OmegaConf.to_container(cfg, resolve=True)
    for key, kw in (("episodes", dict(integer=True, minimum=1)), ("seed_start", dict(integer=True, minimum=0)),
                    ("max_steps", dict(integer=True, minimum=1)), ("arrive_threshold", dict(positive=True)),
                    ("batch", dict(integer=True, minimum=1)), ("chunk", dict(integer=True, minimum=1))):
        cli.number(raw, key, **kw)
    if raw["devices"] is not None:
        cli.number(raw, "devices", integer=True, minimum=1)
    name = sim.controller_name(raw["controller"], raw["planner"], HydraConfig.get().runtime.choices.get("planner"))
    if raw.get("suite"):
        return _suite(raw, name)
    world_arg = str(raw["world"])
    world = sim.resolve_world(_abs(world_arg) if _abs(world_arg).is_file() else world_arg,
                              ROOT / "configs" / "worlds")
    route = sim.load_route(_abs(raw["route"])) if raw["route"] else None
    out = _abs(raw["out"]) if raw["out"] else pathlib.Path(HydraConfig.get().runtime.output_dir) / (
        f"batch_{sim.world_tag(world)}_{name}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    planner_cfg = sim.with_route_settings(
        raw["planner"], _abs(raw["route"]) if raw["route"] else None,
        keep=sim.overridden_keys(HydraConfig.get().overrides.task))
    seeds = list(range(int(raw["seed_start"]), int(raw["seed_start"]) + int(raw["episodes"])))
    log.info("compiling the batched episode (the first chunk)")
    record = bool(raw["record_trajectory"]) or bool(raw["plot"])
    report = run(world, route, name, planner_cfg, raw["robot"], seeds, int(raw["batch"]),
                 int(raw["max_steps"]), float(raw["arrive_threshold"]), raw["devices"], record,
                 bool(raw["progress_bar"]), int(raw["chunk"]))
    report["settings"] = _settings(raw, world, raw["route"] and _abs(raw["route"]), name, seeds, planner_cfg)
    written = sim.write_report(report, out, f"{sim.world_tag(world)} / {name} (MJX)", bool(raw["plot"]),
                               bool(raw["record_trajectory"]))
    t = report["timing"]
    if t["scene_steps_per_s"] is not None:
        print(f"{t['scene_steps_per_s']:.0f} scene-steps/s on {t['devices']} device(s) after the first "
              f"chunk ({t['first_chunk_s']:.1f} s, with compilation)")
    print("wrote " + ", ".join(map(str, written)))
    return report["summary"]


if __name__ == "__main__":
    main()
