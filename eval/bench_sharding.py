"""Batched MJX rollouts sharded over local devices (``jax.sharding``) against the same batch on
one device: equality per scene and speed. Not a test; prints a table and writes JSON.

    python eval/bench_sharding.py               # 2 host CPU devices (forced), batch 8, 40 steps
    python eval/bench_sharding.py 16 60         # batch, steps
    python eval/bench_sharding.py 8 40 early    # the planner's early-exit loops (lax.while_loop)

On a CPU host it splits the process's XLA work over ``--xla_force_host_platform_device_count=2``
devices (one thread each), set below before jax is imported; on GPU/TPU hosts set
``MFNEUPAN_SHARD_DEVICES=0`` to keep the real devices. The rollout is the tuner's (fixed-length
PAN loop, ``pan_early_exit=False``), or with ``early`` the planner's default early-exit loops.
"""

from __future__ import annotations

import json
import os
import sys
import time

if os.environ.get("MFNEUPAN_SHARD_DEVICES", "2") != "0":
    os.environ["XLA_FLAGS"] = (f"--xla_force_host_platform_device_count="
                               f"{os.environ.get('MFNEUPAN_SHARD_DEVICES', '2')} "
                               "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
from mfneupan_jax import cli  # noqa: E402 - XLA reads its flags at the first computation

cli.host_device_pool()  # more XLA threads than forced host devices

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import Mesh, NamedSharding, PartitionSpec  # noqa: E402

from mfneupan_jax import planner as P  # noqa: E402
from mfneupan_jax.dune import load_dune  # noqa: E402
from mfneupan_jax.robot import make_robot  # noqa: E402
from mfneupan_jax.sim import mjx_env as M  # noqa: E402


def _timed(f, *args):
    t0 = time.perf_counter()
    out = jax.block_until_ready(f(*args))
    return out, time.perf_counter() - t0


def main(batch: int = 8, steps: int = 40, early_exit: bool = False) -> dict:
    devices = jax.devices()
    if batch % len(devices):
        raise SystemExit(f"error: batch {batch} must be a multiple of the {len(devices)} devices")
    robot = make_robot(length=1.6, width=2.0)
    cfg = M.MjxSceneConfig(num_obstacles=4, steps=steps)
    env = M.make_env(cfg, robot)
    pcfg = P.PlannerConfig(pan_early_exit=early_exit)
    path = P.make_path(pcfg, np.array([[0, 0, 0], [cfg.route_length, 0, 0]]))
    params = P.PlannerParams(weights=P.PlannerWeights(), dune=load_dune()[0])
    scenes = M.random_scenes(jax.random.PRNGKey(1), cfg, batch, robot)
    run = jax.jit(jax.vmap(lambda p, s: M.rollout(p, pcfg, env, s, path).poses, in_axes=(None, 0)))

    print(f"{len(devices)} devices; compiling the batch-{batch} rollout on one device...", flush=True)
    _timed(run, params, scenes)
    one, t_one = _timed(run, params, scenes)
    mesh = Mesh(np.array(devices), ("batch",))
    sharded_scenes = jax.device_put(scenes, NamedSharding(mesh, PartitionSpec("batch")))
    replicated = jax.device_put(params, NamedSharding(mesh, PartitionSpec()))
    print("compiling the sharded rollout...", flush=True)
    _timed(run, replicated, sharded_scenes)
    shard, t_shard = _timed(run, replicated, sharded_scenes)
    # what each device runs: its slice of the batch alone, unsharded
    per = batch // len(devices)
    slices = np.concatenate([np.asarray(run(params, jax.tree.map(lambda a: a[i:i + per], scenes)))  # noqa: B023
                             for i in range(0, batch, per)])
    res = {
        "devices": len(devices), "batch": batch, "steps": steps, "pan_early_exit": early_exit,
        "one_device_s": t_one, "sharded_s": t_shard, "speedup": t_one / t_shard,
        "max_diff_sharded_vs_device_slices_m": float(np.max(np.abs(np.asarray(shard) - slices))),
        "max_diff_sharded_vs_one_device_m": float(jnp.max(jnp.abs(shard - one))),
        "first_step_diff_sharded_vs_one_device_m": float(jnp.max(jnp.abs(shard[:, 0] - one[:, 0]))),
    }
    for k, v in res.items():
        print(f"{k:45s} {v:.6g}" if isinstance(v, float) else f"{k:45s} {v}")
    return res


if __name__ == "__main__":
    args = [int(a) for a in sys.argv[1:3]]
    out = main(*args, early_exit="early" in sys.argv[3:])
    path = os.environ.get("MFNEUPAN_BENCH_OUT", "results/bench_sharding.json")
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "w") as f:
        json.dump(out, f, indent=1)
    print(f"wrote {path}")
