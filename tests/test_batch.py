"""The batch engine's entry point (eval/run_batch.py): IR-SIM's per-episode JSON keys, chunks,
and sharding over two forced host devices with the results of one device."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]

# run_episode's keys (mfneupan_jax.sim.episodes): what compare_runs and the tables read
_IRSIM_KEYS = {
    "seed", "success", "collision", "timeout", "steps", "collision_step", "path_length_m",
    "min_clearance_m", "final_distance_m", "controller_arrived", "stopped_steps",
    "stall_break_steps", "phantom_returns", "step_ms_median", "step_ms_p95", "step_ms_first",
    "step_ms_median_after_first", "step_ms_p95_after_first", "route_length_m",
    "velocity_rmse_mps", "velocity_rmse_moving_mps", "id_switches",
}


def _run_batch_module():
    spec = importlib.util.spec_from_file_location("run_batch", ROOT / "eval" / "run_batch.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_run_batch_sharded_over_two_devices_equals_one_device(tmp_path):
    """Three episodes of the small world in chunks of two (the last one padded), sharded over two
    forced host devices by the CLI, are the episodes of the same chunks on one device."""
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2 "
           "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"}
    out = tmp_path / "b.json"
    res = subprocess.run([sys.executable, str(ROOT / "eval" / "run_batch.py"), "world=small",
                          "planner=neupan", "episodes=3", "batch=2", "max_steps=40", f"out={out}",
                          "progress_bar=false", f"hydra.run.dir={tmp_path}/h"],
                         capture_output=True, text=True, cwd=tmp_path, env=env)
    assert res.returncode == 0, res.stderr[-3000:]
    report = json.loads(out.read_text())
    assert out.with_suffix(".csv").is_file() and out.with_suffix(".png").is_file()
    assert report["timing"]["devices"] == 2 and report["settings"]["simulator"] == "mjx"
    eps = report["episodes"]
    assert [e["seed"] for e in eps] == [0, 1, 2]
    assert all(set(e) == _IRSIM_KEYS | {"rvo_overflow_steps"} for e in eps)
    assert report["summary"]["episodes"] == 3
    # the small world is static with a fixed start: every seed is the same episode, and the
    # neupan planner drives it as in IR-SIM (tests/test_irsim.py: 7.9-9.0 m, clear of obstacles)
    assert all(e["success"] and not e["collision"] for e in eps)
    assert 7.9 < eps[0]["path_length_m"] < 9.0 and eps[0]["min_clearance_m"] > 1.0

    # the same chunks on one device (this process)
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from mfneupan_jax import sim

    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base=None):
        cfg = OmegaConf.to_container(compose(config_name="run_batch", overrides=["planner=neupan"]),
                                     resolve=True)
    world = sim.resolve_world("small", ROOT / "configs" / "worlds")
    one = _run_batch_module().run(world, None, "neupan", cfg["planner"], cfg["robot"], [0, 1, 2],
                                  2, 40, 0.1, devices=1, progress_bar=False)
    assert one["timing"]["devices"] == 1
    for a, b in zip(one["episodes"], eps):
        assert a == b


def test_dwa_runs_in_the_batch_engine_and_bad_input_is_refused(tmp_path):
    """planner=dwa batched in MJX (more episodes than slots: slots refill) reaches the goal of
    the small world clear of obstacles; an unregistered planner and a bad value are refused."""
    from mfneupan_jax import sim
    from mfneupan_jax.sim import mjx_world, worlds

    world = sim.resolve_world("small", ROOT / "configs" / "worlds")
    spec = worlds.load_world(world)
    bp = mjx_world.batch_planner("dwa", {}, {"length": 1.6, "width": 2.0})
    assert bp.is_dwa
    full = sim.build_route(np.asarray(spec.robot_start), np.asarray(spec.robot_goal), None)
    import jax
    import jax.numpy as jnp

    run = mjx_world.make_batch_runner(spec, bp, full.waypoints, max_steps=120, slots=2)
    res = run(jax.vmap(jax.random.PRNGKey)(jnp.arange(3)))
    eps = mjx_world.episode_dicts(res, [0, 1, 2], 0.1, 8.0)
    assert [e["seed"] for e in eps] == [0, 1, 2]
    assert all(e["success"] and e["min_clearance_m"] > 0.5 for e in eps), eps
    assert len({e["steps"] for e in eps}) == 1  # a static world: the same episode for every seed
    with pytest.raises(ValueError, match="does not run in the batch engine"):
        mjx_world.batch_planner("my_planner", {}, None)
    res = subprocess.run([sys.executable, str(ROOT / "eval" / "run_batch.py"), "batch=0",
                          "progress_bar=false", f"hydra.run.dir={tmp_path}/h"],
                         capture_output=True, text=True, cwd=tmp_path)
    assert res.returncode == 2 and res.stderr.strip().splitlines()[-1].startswith("error: ")
    assert "batch" in res.stderr.strip().splitlines()[-1]
    assert np.all([not p.suffix == ".json" for p in tmp_path.rglob("*")])
