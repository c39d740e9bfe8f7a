"""Closed-loop evaluation in IR-SIM (headless), one episode per seed.

    python eval/run_irsim.py world=corridor planner=neupan episodes=10 max_steps=1000 out=results/c.json
    python eval/run_irsim.py world=../shared/anchors/irsim_worlds/dyna_obs/env.yaml \
        route=../shared/anchors/irsim_worlds/dyna_obs/reference_planner.yaml planner=neupan_gtvel
    python eval/run_irsim.py world=small episodes=1 save_gif=true
    python eval/run_irsim.py world=... lidar.angle_range=6.2831852 lidar.number=200 \
        planner.perception.fov_half_angle=3.1415926   # a 360-degree lidar (sensing ablation)

Writes a JSON {"episodes", "summary", "settings"}, a CSV and a PNG (robot paths and path length
per seed, coloured by outcome; ``plot=false`` skips it) beside it, and prints a table.
Relative paths are resolved against the directory you launched from.
"""

from __future__ import annotations

import os

# One XLA/BLAS thread: set before jax/numpy are imported (see STACK_NOTES). An explicit
# environment setting wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
os.environ.setdefault("MPLBACKEND", "Agg")

import logging  # noqa: E402
import pathlib  # noqa: E402
import platform  # noqa: E402

import hydra  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from hydra.utils import get_original_cwd  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402
from tqdm import tqdm  # noqa: E402

from mfneupan_jax import cli  # noqa: E402
from mfneupan_jax import sim  # noqa: E402

log = logging.getLogger(__name__)
ROOT = pathlib.Path(__file__).resolve().parents[1]


def _abs(path: str) -> pathlib.Path:
    p = pathlib.Path(path).expanduser()
    return p if p.is_absolute() else pathlib.Path(get_original_cwd()) / p


@hydra.main(version_base=None, config_path="../configs", config_name="run_irsim")
@cli.user_errors
def main(cfg: DictConfig) -> dict:
    cli.setup()
    raw = OmegaConf.to_container(cfg, resolve=True)
    for key, kw in (("episodes", dict(integer=True, minimum=1)), ("seed_start", dict(integer=True, minimum=0)),
                    ("max_steps", dict(integer=True, minimum=1)), ("arrive_threshold", dict(positive=True)),
                    ("workers", dict(integer=True, minimum=1))):
        cli.number(raw, key, **kw)
    choices = HydraConfig.get().runtime.choices
    name = sim.controller_name(raw["controller"], raw["planner"], choices.get("planner"))
    world_arg = str(raw["world"])
    world = sim.resolve_world(
        _abs(world_arg) if _abs(world_arg).is_file() else world_arg, ROOT / "configs" / "worlds"
    )
    route = sim.load_route(_abs(raw["route"])) if raw["route"] else None
    world_tag = sim.world_tag(world)
    world_source = world
    lidar = {k: v for k, v in (raw.get("lidar") or {}).items() if v is not None}
    if lidar:  # sensing ablation: a patched copy of the world in the run directory
        world = sim.with_lidar(world, pathlib.Path(HydraConfig.get().runtime.output_dir) / "worlds", **lidar)
    out = _abs(raw["out"]) if raw["out"] else pathlib.Path(HydraConfig.get().runtime.output_dir) / (
        f"irsim_{world_tag}_{name}.json"
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    settings = sim.EpisodeSettings(
        max_steps=int(raw["max_steps"]),
        arrive_threshold=float(raw["arrive_threshold"]),
        save_gif=bool(raw["save_gif"]),
        gif_dir=str(out.parent) if raw["save_gif"] else None,
        record_trajectory=bool(raw["record_trajectory"]) or bool(raw["plot"]),
        log_level=str(raw["log_level"]),
        repair_phantom_returns=bool(raw["repair_phantom_returns"]),
        trace_radius=float(raw["trace_radius"]),
    )
    seeds = list(range(int(raw["seed_start"]), int(raw["seed_start"]) + int(raw["episodes"])))

    shadows = raw.get("shadow_perception") or {}

    planner_cfg = sim.with_route_settings(
        raw["planner"], _abs(raw["route"]) if raw["route"] else None,
        keep=sim.overridden_keys(HydraConfig.get().overrides.task))

    spec = sim.ControllerSpec(name, planner_cfg, raw["robot"], shadows or None)
    controller = spec.build()  # config errors surface here, before any episode
    workers = int(raw["workers"])

    desc = f"{world_tag}/{name}"
    bar = tqdm(total=len(seeds), desc=f"{desc} (compiling...)", unit="ep", disable=not raw["progress_bar"])
    steps = tqdm(total=settings.max_steps, unit="step", leave=False,
                 disable=not raw["progress_bar"] or workers > 1)
    log.info("compiling the planner (the first step; later runs load it from the compilation cache)")
    compiled = False

    def on_step(t: int) -> None:
        nonlocal compiled
        if not compiled:  # the first step compiled: restart the clocks so ETAs exclude it
            compiled = True
            bar.set_description(desc)
            bar.reset()
            steps.reset()
        steps.update(t - steps.n)

    def on_episode(ep: dict) -> None:
        if workers > 1 and bar.n == 0:
            bar.set_description(f"{desc} ({workers} workers)")
        bar.update(1)
        bar.set_postfix(seed=ep["seed"], ok=ep["success"], coll=ep["collision"], steps=ep["steps"])
        steps.reset()

    report = sim.run_episodes(
        world,
        spec if workers > 1 else (lambda: controller),
        seeds,
        route,
        settings,
        on_episode=on_episode,
        on_step=on_step,
        workers=workers,
    )
    steps.close()
    bar.close()

    report["settings"] = {
        "world": str(world),
        "world_source": str(world_source),
        "lidar": lidar or None,
        "route": str(_abs(raw["route"])) if raw["route"] else None,
        "controller": name,
        "seeds": seeds,
        "workers": workers,
        "max_steps": settings.max_steps,
        "arrive_threshold": settings.arrive_threshold,
        "repair_phantom_returns": settings.repair_phantom_returns,
        "planner": planner_cfg,
        "robot": raw["robot"],
        "shadow_perception": shadows or None,
        "versions": sim.versions(),
        "machine": platform.machine(),
        "cpu": sim.cpu_name(),
        "xla_flags": os.environ.get("XLA_FLAGS"),
        "step_ms": "wall time of controller.act() per step (includes jit compile on the first call)",
    }
    written = sim.write_report(report, out, f"{world_tag} / {name}", bool(raw["plot"]),
                               bool(raw["record_trajectory"]))
    print("wrote " + ", ".join(map(str, written)))
    return report["summary"]


if __name__ == "__main__":
    main()
