"""Controllers for the closed-loop runners: the protocol, the registry, the planners as controllers.

A controller plugs into :func:`mfneupan_jax.sim.episodes.run_episode` through a tiny protocol
(``reset`` / ``act``) and a registry name -> factory(planner config, robot config); the planner
config groups of ``configs/planner/`` name these controllers. :func:`with_route_settings` merges
a reference planner YAML's weights and limits into a config that asks for them
(``planner=neupan_ref``).
"""

from __future__ import annotations

import dataclasses
import importlib
import os
from typing import Any, Callable, Mapping, Protocol, runtime_checkable

import numpy as np
import yaml

__all__ = [
    "Observation", "ControlResult", "Controller", "CONTROLLERS", "register_controller",
    "make_controller", "PlannerController", "MfNeuPANController", "MfNeuPANOracleController",
    "DWAController", "route_planner_settings", "with_route_settings", "overridden_keys",
]




@dataclasses.dataclass(frozen=True)
class Observation:
    """What a controller sees at one simulation step (world frame, numpy arrays).

    Attributes:
      pose: (3,) robot [x, y, theta].
      points: (N, 2) lidar returns in the world frame (N may be 0).
      velocities: (N, 2) true world-frame velocities of those points, or None unless the
        controller asked for them (``uses_true_velocities``).
      step_index: simulation step number t (0 at the first action).
      dt: simulation step time in seconds.
    """

    pose: np.ndarray
    points: np.ndarray
    velocities: np.ndarray | None
    step_index: int
    dt: float = 0.1


@dataclasses.dataclass(frozen=True)
class ControlResult:
    """A controller's answer.

    Attributes:
      action: (2,) [v, w] for the differential-drive robot.
      arrived: the controller believes it reached the route end (informative only; success is
        judged by the runner from the true pose).
      extra: per-step diagnostics. Keys the runner understands:
        ``point_velocities`` (N, 2) velocity estimate per observed point (scored against the
        simulator's true point velocities: RMSE), ``point_track_ids`` (N,) int track id per point,
        -1 for none (scored as identity switches against the true object each point lies on),
        ``stopped`` (bool, counted), ``min_distance`` (float, the planner's clearance estimate).
        Other keys are ignored.
    """

    action: np.ndarray
    arrived: bool = False
    extra: Mapping[str, Any] = dataclasses.field(default_factory=dict)


@runtime_checkable
class Controller(Protocol):
    """A closed-loop controller. ``uses_true_velocities`` (optional attribute, default False)
    asks the runner to put the simulator's true point velocities into ``Observation``. An
    optional ``shadow_estimates(obs) -> {name: (velocities (N, 2), track ids (N,))}``, called
    after the timed ``act``, has further perceptions scored on the same scans (evaluation only)."""

    def reset(
        self, pose: np.ndarray, route_waypoints: np.ndarray, curve_style: str, min_radius: float
    ) -> None: ...

    def act(self, obs: Observation) -> ControlResult: ...


ControllerFactory = Callable[[dict, "dict | None"], Controller]

# name -> factory(planner_cfg, robot_cfg) or a lazy "module:attribute" string naming one.
CONTROLLERS: dict[str, ControllerFactory | str] = {}


def register_controller(name: str, factory: ControllerFactory | str | None = None):
    """Registers ``factory`` under ``name`` (usable as a decorator when ``factory`` is None).

    ``factory`` may be a lazy ``"package.module:attribute"`` string, imported on first use.
    """
    if factory is None:

        def deco(f):
            CONTROLLERS[name] = f
            return f

        return deco
    CONTROLLERS[name] = factory
    return factory


def controller_name(explicit: str | None, planner_cfg: Mapping[str, Any], choice: str | None) -> str:
    """The registered controller an entry point builds: ``explicit`` (its ``controller=`` key),
    else the planner config's own ``controller`` key (a preset that extends another, such as the
    tuner's ``tuned_weights.yaml``: ``controller: mfneupan``), else the ``planner=`` choice."""
    name = explicit or planner_cfg.get("controller") or choice
    if not name:
        raise ValueError("no controller: pass controller=<name> or a planner= preset")
    return str(name)


def make_controller(name: str, cfg: Mapping[str, Any], robot_cfg: Mapping[str, Any] | None):
    """Builds the controller registered as ``name`` from a planner config and a robot config."""
    if name not in CONTROLLERS:
        raise KeyError(f"unknown controller {name!r}; registered: {sorted(CONTROLLERS)}")
    factory = CONTROLLERS[name]
    if isinstance(factory, str):
        module, _, attr = factory.partition(":")
        try:
            factory = getattr(importlib.import_module(module), attr)
        except (ImportError, AttributeError) as e:
            raise ImportError(
                f"controller {name!r} is registered as {CONTROLLERS[name]!r}, which cannot be "
                f"imported: {e}"
            ) from e
        CONTROLLERS[name] = factory
    cfg = dict(cfg)
    cfg.pop("from_route", None)  # consumed by with_route_settings
    cfg.pop("controller", None)  # consumed by controller_name
    return factory(cfg, None if robot_cfg is None else dict(robot_cfg))


class PlannerController:
    """Wraps the single-frame planner (``mfneupan_jax.planner.Planner``) as a ``Controller``.

    With ``uses_true_velocities`` the simulator's true point velocities go into the planner's
    point-velocity input (the reference's ``-v`` mode).
    """

    def __init__(
        self,
        planner_cfg: Mapping[str, Any],
        robot_cfg: Mapping[str, Any] | None = None,
        uses_true_velocities: bool = False,
        checkpoint: str | os.PathLike | None = None,
    ):
        from mfneupan_jax.planner import Planner  # noqa: PLC0415 - heavy, lands separately

        self.planner = Planner.from_dict(
            dict(planner_cfg), None if robot_cfg is None else dict(robot_cfg), checkpoint=checkpoint
        )
        self.uses_true_velocities = bool(uses_true_velocities)

    def reset(self, pose, route_waypoints, curve_style, min_radius) -> None:
        self.planner.set_path(
            np.asarray(route_waypoints, dtype=np.float64),
            curve_style=curve_style,
            min_radius=float(min_radius),
        )
        self.planner.reset(np.asarray(pose, dtype=np.float64))

    def act(self, obs: Observation) -> ControlResult:
        out = self.planner.step(
            obs.pose,
            obs.points,
            velocities=obs.velocities if self.uses_true_velocities else None,
        )
        extra = {**_policy_flags(out),
                 "opt_states": np.asarray(out.opt_states),
                 "ref_states": np.asarray(out.ref_states)}
        return ControlResult(np.asarray(out.action, dtype=np.float64), bool(out.arrived), extra)


def _policy_flags(out) -> dict[str, Any]:
    """A planner step's policy state for the runner (counts, and the trace of ``trace_radius``):
    stopped, the stall break, the stall counter (steps), the grid re-route, the guard / escape replacing NRMP's
    command, the danger trigger and the planner's clearance estimate."""
    s = out.stats
    return {"stopped": bool(out.stopped), "stall_break": bool(s.stall_break), "stall": int(s.stall),
            "reroute": bool(s.reroute),
            "escape": bool(s.escape), "danger": bool(s.danger), "min_distance": float(out.min_distance)}


def _neupan_factory(cfg, robot_cfg):
    return PlannerController(cfg, robot_cfg, uses_true_velocities=False)


def _neupan_gtvel_factory(cfg, robot_cfg):
    return PlannerController(cfg, robot_cfg, uses_true_velocities=True)


class MfNeuPANController:
    """IR-SIM controller around :class:`mfneupan_jax.multiframe.MfNeuPAN`.

    Uses ``obs.pose`` and ``obs.points`` only (``uses_true_velocities`` is False); it reports
    per-point velocity estimates and track ids for the runner's RMSE and identity-switch scores.
    """

    uses_true_velocities = False

    def __init__(self, planner_cfg: Mapping[str, Any], robot_cfg: Mapping[str, Any] | None = None,
                 checkpoint=None):
        from mfneupan_jax import multiframe  # noqa: PLC0415 - heavy, lands separately

        self.mf = multiframe.MfNeuPAN.from_dict(planner_cfg, robot_cfg, checkpoint=checkpoint)
        self.shadows: dict = {}

    def add_shadow_perception(self, name: str, overrides: Mapping[str, Any] | None = None) -> None:
        """Also runs a :class:`mfneupan_jax.multiframe.ShadowPerception`: this planner's perception config with
        ``overrides`` (strict keys), on the same scans; :meth:`shadow_estimates` returns its per-point
        estimates for the runner's scores. Evaluation only."""
        from mfneupan_jax import multiframe  # noqa: PLC0415
        from mfneupan_jax.config import ConfigError, from_dict  # noqa: PLC0415
        from mfneupan_jax.perception import PerceptionConfig  # noqa: PLC0415

        if overrides is not None and not isinstance(overrides, Mapping):
            raise ConfigError(f"shadow_perception.{name}: expected a mapping of perception keys, "
                              f"got {type(overrides).__name__}")
        base = dataclasses.asdict(self.mf.perception_cfg)
        cfg = from_dict(PerceptionConfig, {**base, **dict(overrides or {})}, f"shadow_perception.{name}")
        self.shadows[str(name)] = multiframe.ShadowPerception(cfg, self.mf.multiframe_cfg.max_input_points)

    def shadow_estimates(self, obs) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Each shadow perception's ``(velocity (N, 2), track id (N,))`` per point of ``obs``
        (the runner calls it after the timed :meth:`act`, so step times exclude it)."""
        pts = np.asarray(obs.points, np.float64).reshape(-1, 2)
        return {k: sh.observe(obs.pose, pts) for k, sh in self.shadows.items()}

    def reset(self, pose, route_waypoints, curve_style, min_radius) -> None:
        self.mf.set_path(np.asarray(route_waypoints, np.float64), curve_style=curve_style,
                         min_radius=float(min_radius))
        self.mf.reset(np.asarray(pose, np.float64))
        for sh in self.shadows.values():
            sh.reset()

    def _step(self, obs, pts):
        return self.mf.step(obs.pose, pts)

    def act(self, obs):
        from mfneupan_jax import multiframe  # noqa: PLC0415

        pts = np.asarray(obs.points, np.float64).reshape(-1, 2)
        out, diag = self._step(obs, pts)
        vel, ids = multiframe.per_input_estimates(diag, pts.shape[0], pts)
        extra = {
            **_policy_flags(out),
            "opt_states": np.asarray(out.opt_states),
            "ref_states": np.asarray(out.ref_states),
            "point_velocities": vel,
            "point_track_ids": ids,
            "n_tracks": int(diag["counters"]["n_tracks"]),
            "multiframe_points": int(diag["multiframe_points"].shape[0]),
        }
        return ControlResult(np.asarray(out.action, np.float64), bool(out.arrived), extra)


class MfNeuPANOracleController(MfNeuPANController):
    """Oracle ablation (``planner=mfneupan_gtvel``, simulation only): :class:`MfNeuPANController`
    with the simulator's true point velocities in place of the estimated ones
    (``MfNeuPAN.step(true_velocities=...)``); clustering, tracking, history and the planner are
    unchanged. It measures how much of the remaining failure is velocity estimation error."""

    uses_true_velocities = True

    def _step(self, obs, pts):
        return self.mf.step(obs.pose, pts, true_velocities=obs.velocities)


def mfneupan_controller(planner_cfg, robot_cfg=None):
    """Registry factory for ``planner=mfneupan`` and its presets."""
    return MfNeuPANController(planner_cfg, robot_cfg)


def mfneupan_oracle_controller(planner_cfg, robot_cfg=None):
    """Registry factory for ``planner=mfneupan_gtvel`` (true velocities; evaluation only)."""
    return MfNeuPANOracleController(planner_cfg, robot_cfg)


class DWAController:
    """:class:`mfneupan_jax.dwa.DWAPlanner` as an IR-SIM ``Controller`` (``planner=dwa``); uses ``obs.pose`` and
    ``obs.points`` only, like :class:`PlannerController`."""

    uses_true_velocities = False

    def __init__(self, planner_cfg: Mapping[str, Any], robot_cfg: Mapping[str, Any] | None = None):
        from mfneupan_jax.dwa import DWAPlanner  # noqa: PLC0415

        self.planner = DWAPlanner.from_dict(dict(planner_cfg),
                                            None if robot_cfg is None else dict(robot_cfg))

    def reset(self, pose, route_waypoints, curve_style, min_radius) -> None:
        self.planner.set_path(np.asarray(route_waypoints, np.float64), curve_style=curve_style,
                              min_radius=float(min_radius))
        self.planner.reset(np.asarray(pose, np.float64))

    def act(self, obs):
        out = self.planner.step(obs.pose, obs.points)
        action = np.asarray(out.action, np.float64)
        extra = {
            "stopped": bool(np.all(action == 0.0)),
            "min_distance": float(out.stats.min_clearance),
            "fallback": bool(out.stats.fallback),
            "opt_states": np.asarray(out.trajectory),
        }
        return ControlResult(action, bool(out.arrived), extra)


def dwa_controller(planner_cfg, robot_cfg=None):
    """Registry factory for ``planner=dwa``."""
    return DWAController(planner_cfg, robot_cfg)


register_controller("neupan", _neupan_factory)
register_controller("neupan_gtvel", _neupan_gtvel_factory)
# the reference NeuPAN's behaviour (planner/neupan_ref.yaml), the faithful single-frame baseline
register_controller("neupan_ref", _neupan_factory)
# the dynamic window approach (planner/dwa.yaml), the classical baseline
register_controller("dwa", dwa_controller)
# perception + prediction + planner from raw points
register_controller("mfneupan", mfneupan_controller)
register_controller("mfneupan_gtvel", mfneupan_oracle_controller)
# mfneupan for static scenes: the stall break, a 3 s history and the static-point memory
# (planner/mfneupan_static.yaml)
register_controller("mfneupan_static", mfneupan_controller)


# reference planner YAML (section, key) -> (PlannerConfig key or "weights.<name>")
_ROUTE_SETTINGS = {
    (None, "receding"): "receding",
    (None, "step_time"): "step_time",
    (None, "ref_speed"): "ref_speed",
    (None, "collision_threshold"): "collision_threshold",
    ("robot", "max_acce"): "max_accel",
    ("pan", "iter_num"): "iter_num",
    ("pan", "dune_max_num"): "dune_max_num",
    ("pan", "nrmp_max_num"): "nrmp_max_num",
    ("pan", "iter_threshold"): "iter_threshold",
    ("ipath", "arrive_threshold"): "arrive_threshold",
    ("adjust", "q_s"): "weights.q_s",
    ("adjust", "p_u"): "weights.p_u",
    ("adjust", "eta"): "weights.eta",
    ("adjust", "d_max"): "weights.d_max",
    ("adjust", "d_min"): "weights.d_min",
    ("adjust", "bk"): "weights.bk",
    ("adjust", "ro_obs"): "weights.rho_1",
}


def route_planner_settings(path: str | os.PathLike) -> dict:
    """The planner settings of a reference planner YAML (``reference_planner.yaml``): its MPC,
    PAN and robot limits and its ``adjust`` weights, as overrides of a planner config.

    ``robot.max_speed [v, w]`` sets ``max_speed``, ``max_reverse_speed = v`` (the reference's
    speed box is symmetric) and ``w_clip = w``. Keys the file does not set are left out.
    """
    with open(path) as f:
        data = yaml.safe_load(f) or {}
    out: dict = {}
    for (section, key), target in _ROUTE_SETTINGS.items():
        src = data if section is None else (data.get(section) or {})
        if key not in src or src[key] is None:
            continue
        value = src[key]
        value = [float(x) for x in value] if isinstance(value, (list, tuple)) else value
        if target.startswith("weights."):
            out.setdefault("weights", {})[target.split(".", 1)[1]] = float(value)
        else:
            out[target] = value
    speed = (data.get("robot") or {}).get("max_speed")
    if speed is not None:
        v, w = (float(x) for x in speed)
        out.update(max_speed=[v, w], max_reverse_speed=v, w_clip=w)
    return out


def with_route_settings(planner_cfg: Mapping[str, Any], route_path, keep=()) -> dict:
    """``planner_cfg`` with the reference planner YAML's settings merged in when it asks for them
    (``from_route: true``, e.g. ``planner=neupan_ref``) and a route file is given; the key
    ``from_route`` itself is removed. Keys in ``keep`` (``"ref_speed"``, ``"weights.eta"``: those
    set on the command line) keep the config's value."""
    cfg = dict(planner_cfg)
    if not cfg.pop("from_route", False) or route_path is None:
        return cfg
    extra = route_planner_settings(route_path)
    keep = set(keep)
    weights = dict(cfg.get("weights") or {})
    weights.update({k: v for k, v in extra.pop("weights", {}).items() if f"weights.{k}" not in keep})
    cfg.update({k: v for k, v in extra.items() if k not in keep})
    return {**cfg, "weights": weights}


def overridden_keys(overrides, group: str = "planner") -> set[str]:
    """Keys of ``group`` set by hydra command-line overrides (``planner.weights.eta=20`` ->
    ``"weights.eta"``), for :func:`with_route_settings`."""
    out = set()
    for o in overrides:
        key = str(o).split("=", 1)[0].lstrip("+~")
        if key.startswith(group + "."):
            out.add(key[len(group) + 1:])
    return out
