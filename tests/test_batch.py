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
    "stall_break_steps", "reroute_steps", "phantom_returns", "step_ms_median", "step_ms_p95", "step_ms_first",
    "step_ms_median_after_first", "step_ms_p95_after_first", "route_length_m",
    "velocity_rmse_mps", "velocity_rmse_moving_mps", "id_switches",
}


def _run_batch_module():
    spec = importlib.util.spec_from_file_location("run_batch", ROOT / "eval" / "run_batch.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _dwa_small_world():
    """run_batch.run in this process (one device): five DWA episodes of the small world through
    two slots, 120 steps at most, chunks of six."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from mfneupan_jax import sim

    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base=None):
        cfg = OmegaConf.to_container(compose(config_name="run_batch", overrides=["planner=dwa"]),
                                     resolve=True)
    world = sim.resolve_world("small", ROOT / "configs" / "worlds")
    return _run_batch_module().run(world, None, "dwa", cfg["planner"], cfg["robot"], [0, 1, 2, 3, 4],
                                   2, 120, 0.1, devices=1, progress_bar=False, chunk=6)


def _cli(tmp_path, *args, devices=2):
    env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices} "
           "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"}
    out = tmp_path / "b.json"
    res = subprocess.run([sys.executable, str(ROOT / "eval" / "run_batch.py"), *args, f"out={out}",
                          "progress_bar=false", f"hydra.run.dir={tmp_path}/h"],
                         capture_output=True, text=True, cwd=tmp_path, env=env)
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(out.read_text()), out


def test_batch_runner_refills_slots_with_run_irsims_keys():
    """Five DWA episodes of the small world through two slots (ended episodes' slots take the next
    seed): run_irsim's per-episode keys, every seed the same episode (a static world with a fixed
    start), to the goal and clear of obstacles."""
    rep = _dwa_small_world()
    eps = rep["episodes"]
    assert [e["seed"] for e in eps] == [0, 1, 2, 3, 4] and rep["summary"]["episodes"] == 5
    assert all(set(e) == _IRSIM_KEYS | {"rvo_overflow_steps"} for e in eps)
    assert all(e["success"] and e["min_clearance_m"] > 0.5 for e in eps), eps
    assert len({e["steps"] for e in eps}) == 1


@pytest.mark.slow  # two compilations of the batched episode
def test_run_batch_sharded_over_two_devices_equals_one_device(tmp_path):
    """Five episodes of the small world through two slots (slots refill), each of two forced host
    devices running its share of the queue (shard_map), are the episodes of one device; the JSON
    has run_irsim's per-episode keys, with a CSV and a PNG beside it."""
    report, out = _cli(tmp_path, "world=small", "planner=dwa", "episodes=5", "batch=2", "chunk=6",
                       "max_steps=120")
    assert out.with_suffix(".csv").is_file() and out.with_suffix(".png").is_file()
    assert report["timing"]["devices"] == 2 and report["settings"]["simulator"] == "mjx"
    eps = report["episodes"]
    assert [e["seed"] for e in eps] == [0, 1, 2, 3, 4]
    assert all(set(e) == _IRSIM_KEYS | {"rvo_overflow_steps"} for e in eps)
    assert report["summary"]["episodes"] == 5
    # a static world with a fixed start: every seed is the same episode, to the goal and clear
    assert all(e["success"] and e["min_clearance_m"] > 0.5 for e in eps), eps
    assert len({e["steps"] for e in eps}) == 1

    # the same chunk on one device (this process)
    one = _dwa_small_world()
    assert one["timing"]["devices"] == 1
    for a, b in zip(one["episodes"], eps):
        assert a == b


@pytest.mark.slow
def test_run_batch_neupan_drives_the_small_world_as_in_irsim(tmp_path):
    """planner=neupan in MJX on the small world, 8 slots on each of two host devices (a run that
    stalled before the entry point gave XLA's intra-op pool more threads than devices: each
    device's batched Cholesky waited for pool threads the other programs held): the episode of
    tests/test_irsim.py (7.9-9.0 m, clear of obstacles)."""
    report, _ = _cli(tmp_path, "world=small", "planner=neupan", "episodes=16", "batch=16", "max_steps=60",
                     "plot=false", devices=2)
    assert report["timing"]["devices"] == 2 and len(report["episodes"]) == 16
    for e in report["episodes"]:
        assert e["success"] and not e["collision"]
        assert 7.9 < e["path_length_m"] < 9.0 and e["min_clearance_m"] > 1.0


def test_run_batch_refuses_what_it_cannot_run(tmp_path):
    from mfneupan_jax.sim import mjx_world

    with pytest.raises(ValueError, match="does not run in the batch engine"):
        mjx_world.batch_planner("my_planner", {}, None)
    res = subprocess.run([sys.executable, str(ROOT / "eval" / "run_batch.py"), "batch=0",
                          "progress_bar=false", f"hydra.run.dir={tmp_path}/h"],
                         capture_output=True, text=True, cwd=tmp_path)
    assert res.returncode == 2 and res.stderr.strip().splitlines()[-1].startswith("error: ")
    assert "batch" in res.stderr.strip().splitlines()[-1]
    assert np.all([not p.suffix == ".json" for p in tmp_path.rglob("*")])
