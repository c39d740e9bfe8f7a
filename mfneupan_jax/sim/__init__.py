"""Closed-loop simulation: the IR-SIM adapter, batched MJX rollouts (:mod:`mfneupan_jax.sim.mjx_env`,
imported on its own) and result statistics (:mod:`mfneupan_jax.sim.stats`).

IR-SIM and MuJoCo themselves are imported only when an env is built.
"""

from mfneupan_jax.sim.irsim_env import (
    CONTROLLERS,
    ControlResult,
    Controller,
    EpisodeSettings,
    Observation,
    PlannerController,
    Route,
    build_route,
    format_table,
    load_route,
    make_controller,
    make_env,
    register_controller,
    resolve_world,
    with_lidar,
    world_tag,
    run_episode,
    run_episodes,
    scan_to_world_points,
    summarize,
    table_rows,
)

__all__ = [
    "CONTROLLERS",
    "ControlResult",
    "Controller",
    "EpisodeSettings",
    "Observation",
    "PlannerController",
    "Route",
    "build_route",
    "format_table",
    "load_route",
    "make_controller",
    "make_env",
    "register_controller",
    "resolve_world",
    "with_lidar",
    "world_tag",
    "run_episode",
    "run_episodes",
    "scan_to_world_points",
    "summarize",
    "table_rows",
]
