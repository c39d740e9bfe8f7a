"""Closed-loop simulation: the IR-SIM adapter (:mod:`~mfneupan_jax.sim.irsim_env`), the controllers
and their registry (:mod:`~mfneupan_jax.sim.controllers`), the episode loop
(:mod:`~mfneupan_jax.sim.episodes`), its metrics (:mod:`~mfneupan_jax.sim.metrics`) and result
statistics (:mod:`~mfneupan_jax.sim.stats`); batched MJX rollouts
(:mod:`~mfneupan_jax.sim.mjx_env`, the tuner's scenes) and the batch engine (IR-SIM world YAMLs as
JAX scenes, :mod:`~mfneupan_jax.sim.worlds`, run batched by :mod:`~mfneupan_jax.sim.mjx_world`)
are imported on their own.

IR-SIM and MuJoCo themselves are imported only when an env is built.
"""

from mfneupan_jax.sim.controllers import (
    CONTROLLERS,
    Controller,
    ControlResult,
    DWAController,
    MfNeuPANController,
    MfNeuPANOracleController,
    Observation,
    PlannerController,
    controller_name,
    make_controller,
    overridden_keys,
    register_controller,
    route_planner_settings,
    with_route_settings,
)
from mfneupan_jax.sim.episodes import ControllerSpec, EpisodeSettings, run_episode, run_episodes
from mfneupan_jax.sim.irsim_env import (
    Route,
    build_route,
    constraints_mismatch,
    cpu_name,
    load_route,
    make_env,
    resolve_world,
    scan_to_world_points,
    versions,
    with_lidar,
    world_tag,
)
from mfneupan_jax.sim.metrics import format_table, summarize, table_rows, write_report

__all__ = [
    "CONTROLLERS", "Controller", "ControlResult", "DWAController", "MfNeuPANController",
    "MfNeuPANOracleController", "Observation", "PlannerController", "controller_name", "make_controller",
    "overridden_keys", "register_controller", "route_planner_settings", "with_route_settings",
    "ControllerSpec", "EpisodeSettings", "run_episode", "run_episodes",
    "Route", "build_route", "constraints_mismatch", "cpu_name", "load_route", "make_env",
    "resolve_world", "scan_to_world_points", "versions", "with_lidar", "world_tag",
    "format_table", "summarize", "table_rows", "write_report",
]
