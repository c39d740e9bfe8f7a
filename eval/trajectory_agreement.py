"""The same planner in IR-SIM and in the MJX batch engine on a static world with a fixed start:
how far apart the two trajectories drift, beside IR-SIM against itself with the start moved by
1 micrometre (the episode's own sensitivity). Not a test; prints a table and writes JSON.

    python eval/trajectory_agreement.py                       # convex_obs, neupan, 100 steps
    python eval/trajectory_agreement.py corridor mfneupan 100

The world is one of ``../shared/anchors/irsim_worlds`` (its ``env.yaml`` and
``reference_planner.yaml``); MJX draws IR-SIM's circles as the 64-gons its shapely geometry uses
(``circle_segments=64``), so both simulators cast the lidar against the same shapes.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

import json  # noqa: E402
import pathlib  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402

import numpy as np  # noqa: E402
import yaml  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
ANCHORS = ROOT.parent / "shared" / "anchors" / "irsim_worlds"


def _planner_config(name: str, route: pathlib.Path) -> tuple[dict, dict]:
    from hydra import compose, initialize_config_dir  # noqa: PLC0415
    from omegaconf import OmegaConf  # noqa: PLC0415

    from mfneupan_jax import sim  # noqa: PLC0415

    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base=None):
        cfg = OmegaConf.to_container(compose(config_name="run_irsim", overrides=[f"planner={name}"]),
                                     resolve=True)
    return sim.with_route_settings(cfg["planner"], route), cfg["robot"]


def main(world: str = "convex_obs", name: str = "neupan", steps: int = 100, shift: float = 1e-6) -> dict:
    import jax  # noqa: PLC0415
    import jax.numpy as jnp  # noqa: PLC0415

    from mfneupan_jax import sim  # noqa: PLC0415
    from mfneupan_jax.sim import mjx_world, worlds  # noqa: PLC0415

    env_yaml, route_yaml = ANCHORS / world / "env.yaml", ANCHORS / world / "reference_planner.yaml"
    planner_cfg, robot_cfg = _planner_config(name, route_yaml)
    route = sim.load_route(route_yaml)
    settings = sim.EpisodeSettings(max_steps=steps, record_trajectory=True)
    print(f"{world} / {name}: IR-SIM episode...", flush=True)
    ctrl = sim.make_controller(name, planner_cfg, robot_cfg)
    irsim = np.asarray(sim.run_episode(env_yaml, ctrl, 0, route, settings)["trajectory"])
    doc = yaml.safe_load(env_yaml.read_text())
    doc["robot"][0]["state"][1] = float(doc["robot"][0]["state"][1]) + shift
    with tempfile.TemporaryDirectory() as d:
        moved_yaml = pathlib.Path(d) / "env.yaml"
        moved_yaml.write_text(yaml.safe_dump(doc))
        print(f"IR-SIM episode with the start moved by {shift:g} m...", flush=True)
        moved = np.asarray(sim.run_episode(moved_yaml, ctrl, 0, route, settings)["trajectory"])
    print("MJX episode (compiling)...", flush=True)
    spec = worlds.load_world(env_yaml, circle_segments=64)
    goal = None if spec.robot_goal is None else np.asarray(spec.robot_goal, np.float64)
    full = sim.build_route(np.asarray(spec.robot_start, np.float64), goal, route)
    run = mjx_world.make_batch_runner(spec, mjx_world.batch_planner(name, planner_cfg, robot_cfg),
                                      full.waypoints, full.curve_style, full.min_radius, steps, 0.1,
                                      record_trajectory=True)
    res = run(jax.vmap(jax.random.PRNGKey)(jnp.arange(1)))
    mjx = np.asarray(res.poses[0, : int(res.steps[0]) + 1], np.float64)

    def gaps(a, b):
        n = min(len(a), len(b))
        return np.linalg.norm(a[:n, :2] - b[:n, :2], axis=1)

    g_mjx, g_self = gaps(irsim, mjx), gaps(irsim, moved)
    marks = [k for k in (10, 20, 30, 50, 100) if k < len(g_mjx)]

    def first(g, tol):
        idx = np.flatnonzero(g > tol)
        return int(idx[0]) if idx.size else None

    out = {
        "world": world, "planner": name, "steps": steps, "start_shift_m": shift,
        "mjx_vs_irsim_m": {str(k): float(g_mjx[k]) for k in marks},
        "mjx_vs_irsim_max_m": float(g_mjx.max()),
        "mjx_vs_irsim_first_step_above_1cm": first(g_mjx, 0.01),
        "irsim_vs_moved_start_m": {str(k): float(g_self[k]) for k in marks if k < len(g_self)},
        "irsim_vs_moved_start_max_m": float(g_self.max()),
        "irsim_vs_moved_start_first_step_above_1cm": first(g_self, 0.01),
    }
    print(f"\n{'step':>6} {'MJX - IR-SIM (m)':>18} {'IR-SIM moved ' + format(shift, 'g') + ' m - IR-SIM (m)':>34}")
    for k in marks:
        print(f"{k:6d} {g_mjx[k]:18.2e} {g_self[k] if k < len(g_self) else float('nan'):34.2e}")
    print(f"{'max':>6} {g_mjx.max():18.2e} {g_self.max():34.2e}")
    path = ROOT / "results" / f"trajectory_agreement_{world}_{name}.json"
    path.parent.mkdir(exist_ok=True)
    path.write_text(json.dumps(out, indent=1))
    print(f"wrote {path}")
    return out


if __name__ == "__main__":
    a = sys.argv[1:]
    main(a[0] if a else "convex_obs", a[1] if len(a) > 1 else "neupan", int(a[2]) if len(a) > 2 else 100)
