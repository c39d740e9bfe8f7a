"""Closed-loop evaluation of a planner in IR-SIM (the paper's 2-D simulator).

Notation
--------
Frames: everything the controller sees is in the **world** frame of the IR-SIM scene.
  pose            (3,)   robot state [x, y, theta] (theta in rad, world frame).
  sensor offset   (3,)   lidar mount [ox, oy, oth] in the robot frame (IR-SIM ``offset``).
  ranges          (B,)   one range per beam; beam i points along ``angle_min + i * angle_inc``
                         in the sensor frame (B beams spread evenly over ``angle_range``).
  points          (N, 2) world-frame lidar returns, N <= B (only beams with range < range_max).
  velocities      (N, 2) world-frame velocity of the object each point lies on (IR-SIM's
                         ``has_velocity``), used as planner input only by ``*_gtvel`` controllers
                         and otherwise only to score velocity estimates.

Scan -> world points, for beam i with range r_i < range_max:
  o     = [x, y] + R(theta) [ox, oy]                 (sensor origin in the world)
  p_i   = o + r_i [cos(theta + oth + a_i), sin(theta + oth + a_i)].

Episode (``run_episode``): seed numpy/random and IR-SIM's generator, build the scene headless,
then for t = 0 .. max_steps-1: observe -> ``controller.act`` (timed) -> ``env.step(action)``.
An episode succeeds when the robot centre comes within ``arrive_threshold`` of the route end and
IR-SIM never raised the robot's collision flag. A collision fails the episode; it ends there when
the world's collision mode stops the robot (``stop``, ``unobstructed_obstacles``).

Route: ``[start pose] + ipath.waypoints`` of a ``reference_planner.yaml``-style file (the first
waypoint is dropped when it coincides with the start), or ``[start, env goal]`` without one.

min_clearance_m is the exact minimum Euclidean distance between the robot polygon and every
obstacle shape over the episode, from IR-SIM's shapely geometry (0 while in contact).

Phantom returns: IR-SIM 2.12.0's ray caster reports hits on a zero-length polygon edge (a
repeated vertex, which its ``random_shape`` polygons can have) for every beam, at the projection
of that vertex on the beam: points in free space, often centimetres from the sensor. By default
each return is checked against the obstacle shapes and a return on none is re-cast exactly.

Controllers plug in through a tiny protocol (``reset``/``act``) and a registry name -> factory;
IR-SIM is imported lazily so the rest of the library works without the ``irsim`` extra.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import importlib
import io
import logging
import math
import os
import random
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np
import yaml

from mfneupan_jax.sim.stats import wilson_interval

__all__ = [
    "Observation",
    "ControlResult",
    "Controller",
    "CONTROLLERS",
    "register_controller",
    "make_controller",
    "PlannerController",
    "Route",
    "load_route",
    "build_route",
    "route_planner_settings",
    "with_route_settings",
    "overridden_keys",
    "resolve_world",
    "world_tag",
    "with_lidar",
    "scan_to_world_points",
    "make_env",
    "EpisodeSettings",
    "run_episode",
    "run_episodes",
    "summarize",
    "table_rows",
    "format_table",
]

logger = logging.getLogger(__name__)

_IRSIM_HINT = 'IR-SIM is not installed; install the extra with: pip install -e ".[irsim]"'


def _import_irsim():
    """Imports irsim lazily (it prints its matplotlib backend probing; that output is swallowed)."""
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            import irsim  # noqa: PLC0415
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(_IRSIM_HINT) from e
    return irsim


# --------------------------------------------------------------------------------------------
# Controller protocol and registry
# --------------------------------------------------------------------------------------------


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
        extra = {
            "stopped": bool(out.stopped),
            "stall_break": bool(out.stats.stall_break),
            "min_distance": float(out.min_distance),
            "opt_states": np.asarray(out.opt_states),
            "ref_states": np.asarray(out.ref_states),
        }
        return ControlResult(np.asarray(out.action, dtype=np.float64), bool(out.arrived), extra)


def _neupan_factory(cfg, robot_cfg):
    return PlannerController(cfg, robot_cfg, uses_true_velocities=False)


def _neupan_gtvel_factory(cfg, robot_cfg):
    return PlannerController(cfg, robot_cfg, uses_true_velocities=True)


register_controller("neupan", _neupan_factory)
register_controller("neupan_gtvel", _neupan_gtvel_factory)
# the reference NeuPAN's behaviour (planner/neupan_ref.yaml), the faithful single-frame baseline
register_controller("neupan_ref", _neupan_factory)
# the dynamic window approach (planner/dwa.yaml), the classical baseline, imported on first use
register_controller("dwa", "mfneupan_jax.dwa:irsim_controller")
# perception + prediction + planner from raw points (issue 3), imported on first use
register_controller("mfneupan", "mfneupan_jax.multiframe:irsim_controller")
register_controller("mfneupan_gtvel", "mfneupan_jax.multiframe:irsim_oracle_controller")
# mfneupan for static scenes: the stall break, a 3 s history and the static-point memory
# (planner/mfneupan_static.yaml)
register_controller("mfneupan_static", "mfneupan_jax.multiframe:irsim_controller")


# --------------------------------------------------------------------------------------------
# Routes and worlds
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Route:
    """A path through ``waypoints`` (M, 3) [x, y, theta] joined by ``curve_style`` segments."""

    waypoints: np.ndarray
    curve_style: str = "line"
    min_radius: float = 4.0

    def __post_init__(self):
        w = np.asarray(self.waypoints, dtype=np.float64)
        if w.ndim != 2 or w.shape[1] != 3 or w.shape[0] < 1 or not np.isfinite(w).all():
            raise ValueError(f"route waypoints must be a finite (M, 3) array, got shape {w.shape}")
        if self.curve_style not in ("line", "dubins"):
            raise ValueError(f"curve_style must be 'line' or 'dubins', got {self.curve_style!r}")
        object.__setattr__(self, "waypoints", w)

    @property
    def end(self) -> np.ndarray:
        return self.waypoints[-1]


def _as_waypoints(raw) -> np.ndarray:
    rows = []
    for i, wp in enumerate(raw):
        wp = [float(v) for v in wp]
        if len(wp) == 2:  # heading towards the next waypoint (or the previous heading)
            wp = wp + [math.nan]
        if len(wp) != 3:
            raise ValueError(f"waypoint {i} must be [x, y] or [x, y, theta], got {wp}")
        rows.append(wp)
    w = np.asarray(rows, dtype=np.float64).reshape(-1, 3)
    for i in range(len(w)):
        if math.isnan(w[i, 2]):
            j = min(i + 1, len(w) - 1)
            d = w[j, :2] - w[i - 1 if j == i else i, :2]
            w[i, 2] = math.atan2(d[1], d[0]) if np.any(d) else 0.0
    return w


def load_route(path: str | os.PathLike) -> Route:
    """Reads ``ipath.waypoints`` / ``ipath.curve_style`` / ``ipath.min_radius`` from a YAML file
    (the format of the reference's ``reference_planner.yaml``)."""
    with open(path) as f:
        data = yaml.safe_load(f) or {}
    ipath = data.get("ipath")
    if not isinstance(ipath, Mapping) or "waypoints" not in ipath:
        raise ValueError(f"{path}: no 'ipath.waypoints' list")
    return Route(
        _as_waypoints(ipath["waypoints"]),
        curve_style=str(ipath.get("curve_style", "line")),
        min_radius=float(ipath.get("min_radius", 4.0)),
    )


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


def build_route(start: np.ndarray, goal: np.ndarray | None, route: Route | None) -> Route:
    """The route the robot follows: start + ``route.waypoints``, or start -> ``goal``.

    A first waypoint within 5 cm of the start is dropped (the reference's files repeat the start).
    """
    start = np.asarray(start, dtype=np.float64).reshape(-1)[:3]
    if route is None:
        if goal is None:
            raise ValueError("no route given and the world's robot has no goal")
        goal = np.asarray(goal, dtype=np.float64).reshape(-1)
        if goal.size < 3:
            goal = np.concatenate([goal[:2], [start[2]]])
        return Route(np.stack([start, goal[:3]]), "line")
    w = route.waypoints
    if np.linalg.norm(w[0, :2] - start[:2]) < 0.05:
        w = w[1:]
    return Route(np.concatenate([start[None], w], axis=0), route.curve_style, route.min_radius)


def resolve_world(world: str | os.PathLike, worlds_dir: str | os.PathLike | None = None) -> Path:
    """A world YAML path, or the name of a shipped world (``<worlds_dir>/<name>.yaml``)."""
    p = Path(world)
    if p.suffix in (".yaml", ".yml") and p.is_file():
        return p.resolve()
    if worlds_dir is not None:
        for cand in (Path(worlds_dir) / f"{world}.yaml", Path(worlds_dir) / str(world)):
            if cand.is_file():
                return cand.resolve()
    if p.is_file():
        return p.resolve()
    names = sorted(q.stem for q in Path(worlds_dir).glob("*.yaml")) if worlds_dir else []
    raise FileNotFoundError(f"world {str(world)!r} is neither a YAML file nor a shipped world {names}")


def world_tag(world: str | os.PathLike) -> str:
    """The name reports use for a world file: the folder of an ``env.yaml`` (the IR-SIM
    examples' layout), else the file stem."""
    p = Path(world)
    return p.parent.name if p.stem == "env" else p.stem


_LIDAR_KEYS = ("angle_range", "number", "range_max")


def with_lidar(world: str | os.PathLike, out_dir: str | os.PathLike, **lidar: Any) -> Path:
    """A copy of a world YAML whose robot ``lidar2d`` sensor has the given settings.

    ``lidar`` keys: ``angle_range`` (rad, centred on the heading), ``number`` (beams),
    ``range_max`` (m); ``None`` values are left as they are. The copy is written to
    ``out_dir/<name>/env.yaml``, where ``<name>`` is :func:`world_tag`, so reports keep the
    world's name. Everything else in the
    world is unchanged. Used for sensing ablations, e.g. a 360-degree lidar
    (``angle_range=2 pi``).

    Raises:
      ValueError: an unknown key, a non-positive value, or a world whose robot has no lidar2d.
    """
    unknown = sorted(set(lidar) - set(_LIDAR_KEYS))
    if unknown:
        raise ValueError(f"with_lidar: unknown lidar keys {unknown}; known: {list(_LIDAR_KEYS)}")
    changes = {k: v for k, v in lidar.items() if v is not None}
    for k, v in changes.items():
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"with_lidar: {k} must be a positive number, got {v!r}")
        if k == "number" and int(v) != v:
            raise ValueError(f"with_lidar: number must be an integer, got {v!r}")
    src = Path(world)
    data = yaml.safe_load(src.read_text())
    robots = data.get("robot") if isinstance(data, dict) else None
    robots = robots if isinstance(robots, list) else [robots] if isinstance(robots, dict) else []
    sensors = [s for s in (robots[0].get("sensors") or []) if s.get("type") == "lidar2d"] if robots else []
    if not sensors:
        raise ValueError(f"with_lidar: {src}: the first robot has no lidar2d sensor")
    for k, v in changes.items():
        sensors[0][k] = int(v) if k == "number" else float(v)
    dst = Path(out_dir) / world_tag(src) / "env.yaml"
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.write_text(yaml.safe_dump(data, sort_keys=False))
    return dst


# --------------------------------------------------------------------------------------------
# Sensing
# --------------------------------------------------------------------------------------------


def scan_to_world_points(
    ranges: np.ndarray,
    angles: np.ndarray,
    pose: np.ndarray,
    range_max: float,
    sensor_offset: Sequence[float] = (0.0, 0.0, 0.0),
    valid: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Converts a planar scan into world-frame points (see the module notation).

    Args:
      ranges: (B,) beam ranges.
      angles: (B,) beam angles in the sensor frame.
      pose: (3,) robot pose [x, y, theta] in the world.
      range_max: beams with ``range >= range_max`` (misses) are dropped.
      sensor_offset: [ox, oy, oth] sensor mount in the robot frame.
      valid: optional (B,) bool mask of usable returns (IR-SIM's ``valid``).

    Returns:
      points (N, 2) in the world frame and the (N,) indices of the beams they came from.
    """
    ranges = np.asarray(ranges, dtype=np.float64).reshape(-1)
    angles = np.asarray(angles, dtype=np.float64).reshape(-1)
    if ranges.shape != angles.shape:
        raise ValueError(f"ranges {ranges.shape} and angles {angles.shape} differ")
    x, y, th = (float(v) for v in np.asarray(pose, dtype=np.float64).reshape(-1)[:3])
    ox, oy, oth = (float(v) for v in np.asarray(sensor_offset, dtype=np.float64).reshape(-1)[:3])
    keep = np.isfinite(ranges) & (ranges < range_max)
    if valid is not None:
        keep &= np.asarray(valid, dtype=bool).reshape(-1)
    idx = np.flatnonzero(keep)
    c, s = math.cos(th), math.sin(th)
    origin = np.array([x + c * ox - s * oy, y + s * ox + c * oy])
    beam = th + oth + angles[idx]
    pts = origin[None, :] + ranges[idx, None] * np.stack([np.cos(beam), np.sin(beam)], axis=1)
    return pts.reshape(-1, 2), idx


def _robot_pose(env) -> np.ndarray:
    return np.asarray(env.robot.state, dtype=np.float64).reshape(-1)[:3].copy()


def _observe(env, repair: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """World points, their true velocities, the robot pose, and the number of repaired beams.

    With ``repair``, every return is checked against the obstacle shapes and a return that lies
    on no obstacle (a phantom) is re-cast exactly with shapely: IR-SIM 2.12.0's ray caster treats
    a zero-length polygon edge (a repeated vertex, which ``random_shape`` polygons can have) as
    collinear with every beam and reports a hit at the projection of that vertex on the beam,
    often a few centimetres from the sensor.
    """
    pose = _robot_pose(env)
    lidar = env.robot.lidar
    scan = env.get_lidar_scan()
    n = len(scan["ranges"])
    angles = np.linspace(scan["angle_min"], scan["angle_max"], n)
    offset = lidar.get_offset()
    pts, idx = scan_to_world_points(
        scan["ranges"], angles, pose, scan["range_max"], offset, scan.get("valid")
    )
    vel = np.asarray(scan["velocity"], dtype=np.float64).reshape(2, n).T[idx]
    repaired = 0
    if repair and len(pts):
        pts, vel, repaired = _repair_phantoms(env, pose, pts, vel, angles[idx], offset, scan)
    return pose, pts, vel, repaired


def _repair_phantoms(env, pose, pts, vel, beam_angles, offset, scan, tol=1e-6):
    import shapely  # noqa: PLC0415 - comes with irsim

    obs = [o for o in env.obstacle_list if getattr(o, "_geometry_valid", True)]
    if not obs:
        return pts[:0], vel[:0], len(pts)
    geoms = np.asarray([o.geometry for o in obs], dtype=object)
    d = shapely.distance(shapely.points(pts)[:, None], geoms[None, :])
    bad = np.flatnonzero(d.min(axis=1) > tol)
    if bad.size == 0:
        return pts, vel, 0
    sensing = [k for k, o in enumerate(obs) if not o.unobstructed]
    x, y, th = pose
    ox, oy, oth = (float(v) for v in np.asarray(offset, dtype=np.float64).reshape(-1)[:3])
    origin = np.array([x + np.cos(th) * ox - np.sin(th) * oy, y + np.sin(th) * ox + np.cos(th) * oy])
    o_pt = shapely.Point(origin)
    keep = np.ones(len(pts), dtype=bool)
    pts, vel = pts.copy(), vel.copy()
    rmax = float(scan["range_max"])
    for i in bad:
        a = th + oth + beam_angles[i]
        ray = shapely.LineString([origin, origin + rmax * np.array([np.cos(a), np.sin(a)])])
        best, best_k = rmax, -1
        for k in sensing:
            hit = ray.intersection(geoms[k])
            if not hit.is_empty:
                r = float(o_pt.distance(hit))
                if 1e-9 < r < best:
                    best, best_k = r, k
        if best_k < 0 or best >= rmax:
            keep[i] = False
            continue
        pts[i] = origin + best * np.array([np.cos(a), np.sin(a)])
        vel[i] = np.asarray(obs[best_k].velocity_xy, dtype=np.float64).reshape(2)
    return pts[keep], vel[keep], int(bad.size)


# --------------------------------------------------------------------------------------------
# Environment
# --------------------------------------------------------------------------------------------


def make_env(
    world_path: str | os.PathLike,
    seed: int,
    *,
    render: bool = False,
    gif_dir: str | os.PathLike | None = None,
    log_level: str = "ERROR",
):
    """Seeds numpy, ``random`` and IR-SIM's generator with ``seed`` and builds the scene.

    Headless unless ``render`` (then an off-screen figure whose frames go to ``gif_dir``).
    The robot's lidar always measures point velocities (``has_velocity``): they are needed to
    score velocity estimates and by the ``*_gtvel`` controllers; nothing else changes.
    """
    irsim = _import_irsim()
    np.random.seed(seed)
    random.seed(seed)
    with contextlib.redirect_stdout(io.StringIO()):
        if render:
            env = irsim.make(
                str(world_path), display=False, save_ani=True, seed=seed, log_level=log_level
            )
        else:
            env = irsim.make(str(world_path), headless=True, seed=seed, log_level=log_level)
    if render and gif_dir is not None:
        buf = tempfile.mkdtemp(prefix="irsim_frames_")
        env.path_param.ani_buffer_path = buf
        env.path_param.ani_path = str(gif_dir)
    if env.robot.lidar is None:
        raise ValueError(f"{world_path}: the robot has no lidar2d sensor")
    if not env.robot.lidar.has_velocity:
        env.robot.lidar.has_velocity = True
        env.robot.sensor_step()  # refresh the first scan with velocities
    return env


def _obstacle_geometries(env) -> list:
    return [o.geometry for o in env.obstacle_list if getattr(o, "_geometry_valid", True)]


def _clearance(env) -> float:
    import shapely  # noqa: PLC0415 - comes with irsim

    geoms = _obstacle_geometries(env)
    if not geoms:
        return math.inf
    return float(np.min(shapely.distance(env.robot.geometry, np.asarray(geoms, dtype=object))))


def _obstacle_outlines(env) -> list[dict]:
    """Outline (closed vertex list) and static flag of every obstacle now, for plots."""
    out = []
    for o in env.obstacle_list:
        parts = getattr(o.geometry, "geoms", [o.geometry])  # multi-part geometries: each part
        for g in parts:
            line = g.exterior if g.geom_type == "Polygon" else g
            if line.geom_type not in ("LineString", "LinearRing"):
                continue  # points and other degenerate shapes are not drawn
            xy = np.asarray(line.coords, float)
            if len(xy) >= 2:
                out.append({"static": bool(o.static), "outline": np.round(xy[:, :2], 3).tolist()})
    return out


def _point_owner(env, points: np.ndarray) -> np.ndarray:
    """Index into ``env.obstacle_list`` of the obstacle nearest to each point (-1 if none)."""
    import shapely  # noqa: PLC0415

    obs = env.obstacle_list
    if len(points) == 0 or not obs:
        return np.full(len(points), -1, dtype=int)
    geoms = np.asarray([o.geometry for o in obs], dtype=object)
    d = shapely.distance(shapely.points(points)[:, None], geoms[None, :])
    return np.argmin(d, axis=1)


# --------------------------------------------------------------------------------------------
# Episodes
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class EpisodeSettings:
    """Closed-loop settings shared by all episodes of a run.

    ``repair_phantom_returns`` re-casts lidar returns that lie on no obstacle (an IR-SIM 2.12.0
    ray-casting bug with repeated polygon vertices, see ``_observe``); the number of repaired
    beams is reported per episode as ``phantom_returns``.
    """

    max_steps: int = 1000
    arrive_threshold: float = 0.1
    save_gif: bool = False
    gif_dir: str | None = None
    record_trajectory: bool = False
    log_level: str = "ERROR"
    repair_phantom_returns: bool = True


def _ms_stats(ms: Sequence[float]) -> tuple[float | None, float | None]:
    if len(ms) == 0:
        return None, None
    a = np.asarray(ms, dtype=np.float64)
    return float(np.median(a)), float(np.percentile(a, 95))


class _TrackingScore:
    """Velocity-estimate errors and identity switches of one perception, accumulated per step."""

    def __init__(self):
        self.vel_sq, self.vel_sq_moving, self.vel_n, self.vel_n_moving = 0.0, 0.0, 0, 0
        self.ids = _IdSwitchCounter()
        self.have_ids = False

    def update(self, est, tids, true_vel, owners_fn, moving) -> None:
        """``est``/``tids``: per-input estimates (or None); ``owners_fn()``: true object of each point."""
        if est is not None:
            est = np.asarray(est, dtype=np.float64).reshape(-1, 2)
            if est.shape == true_vel.shape:
                err = np.sum((est - true_vel) ** 2, axis=1)
                mv = np.linalg.norm(true_vel, axis=1) > 0.05
                self.vel_sq += float(err.sum())
                self.vel_n += len(err)
                self.vel_sq_moving += float(err[mv].sum())
                self.vel_n_moving += int(mv.sum())
        if tids is not None:
            tids = np.asarray(tids).reshape(-1).astype(int)
            if tids.shape[0] == len(true_vel):
                self.have_ids = True
                self.ids.update(owners_fn(), tids, moving)

    def metrics(self) -> dict[str, Any]:
        return {
            "velocity_rmse_mps": math.sqrt(self.vel_sq / self.vel_n) if self.vel_n else None,
            "velocity_rmse_moving_mps": (math.sqrt(self.vel_sq_moving / self.vel_n_moving)
                                         if self.vel_n_moving else None),
            "id_switches": self.ids.switches if self.have_ids else None,
        }


class _IdSwitchCounter:
    """Counts identity switches: a true moving object whose majority track id changes."""

    def __init__(self):
        self.last: dict[int, int] = {}
        self.switches = 0

    def update(self, owners: np.ndarray, track_ids: np.ndarray, moving: np.ndarray) -> None:
        for k in np.unique(owners[owners >= 0]):
            if not moving[k]:
                continue
            ids = track_ids[(owners == k) & (track_ids >= 0)]
            if ids.size == 0:
                continue
            vals, counts = np.unique(ids, return_counts=True)
            tid = int(vals[np.argmax(counts)])
            if k in self.last and self.last[k] != tid:
                self.switches += 1
            self.last[k] = tid


def run_episode(
    world_path: str | os.PathLike,
    controller: Controller,
    seed: int,
    route: Route | None = None,
    settings: EpisodeSettings = EpisodeSettings(),
    on_step: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """Runs one closed-loop episode and returns its metrics (a JSON-ready dict)."""
    env = make_env(
        world_path,
        seed,
        render=settings.save_gif,
        gif_dir=settings.gif_dir,
        log_level=settings.log_level,
    )
    try:
        return _run_loop(env, controller, seed, route, settings, on_step)
    finally:
        kw = {}
        if settings.save_gif:
            kw = {"ani_name": f"{Path(world_path).stem}_seed{seed}"}
        with contextlib.redirect_stdout(io.StringIO()):
            env.end(0, **kw)


def _run_loop(env, controller, seed, route, settings, on_step) -> dict[str, Any]:
    dt = float(env.step_time)
    start = _robot_pose(env)
    goal = None if env.robot.goal is None else np.asarray(env.robot.goal, dtype=np.float64)
    full_route = build_route(start, goal, route)
    end_xy = full_route.end[:2]
    controller.reset(start, full_route.waypoints, full_route.curve_style, full_route.min_radius)
    use_gt = bool(getattr(controller, "uses_true_velocities", False))
    moving = np.array([not o.static for o in env.obstacle_list], dtype=bool)

    step_ms: list[float] = []
    path_length = 0.0
    min_clear = _clearance(env)
    collision = bool(env.robot.collision)
    success = False
    steps = 0
    stopped_steps = 0
    break_steps = 0
    phantom_returns = 0
    ctrl_arrived = False
    score = _TrackingScore()
    shadow_scores: dict[str, _TrackingScore] = {}
    trajectory = [start.tolist()] if settings.record_trajectory else None
    start_outlines = _obstacle_outlines(env) if settings.record_trajectory else None
    pose = start
    collision_step = None

    for t in range(settings.max_steps):
        if collision and env.robot.stop_flag:
            break  # the world's collision mode froze the robot
        if np.linalg.norm(pose[:2] - end_xy) < settings.arrive_threshold:
            break
        _, pts, vel, n_rep = _observe(env, settings.repair_phantom_returns)
        phantom_returns += n_rep
        obs = Observation(pose, pts, vel if use_gt else None, t, dt)
        t0 = time.perf_counter()
        res = controller.act(obs)
        step_ms.append((time.perf_counter() - t0) * 1e3)
        action = np.asarray(res.action, dtype=np.float64).reshape(-1)
        if action.shape != (2,) or not np.isfinite(action).all():
            raise ValueError(f"controller returned an invalid action {res.action!r} at step {t}")
        ctrl_arrived = bool(res.arrived)
        extra = res.extra or {}
        stopped_steps += int(bool(extra.get("stopped", False)))
        break_steps += int(bool(extra.get("stall_break", False)))
        owners = functools.cache(lambda: _point_owner(env, pts))
        score.update(extra.get("point_velocities"), extra.get("point_track_ids"), vel, owners, moving)
        shadow_fn = getattr(controller, "shadow_estimates", None)
        for name, (s_vel, s_ids) in (shadow_fn(obs) if shadow_fn is not None else {}).items():
            shadow_scores.setdefault(name, _TrackingScore()).update(s_vel, s_ids, vel, owners, moving)
        if settings.save_gif:
            opt = extra.get("opt_states")
            if opt is not None:
                env.draw_trajectory(np.asarray(opt)[:, :3].T, "r-", refresh=True)
            env.render(0.0)

        env.step(action.reshape(2, 1))
        steps = t + 1
        new_pose = _robot_pose(env)
        path_length += float(np.linalg.norm(new_pose[:2] - pose[:2]))
        pose = new_pose
        if trajectory is not None:
            trajectory.append(pose.tolist())
        min_clear = min(min_clear, _clearance(env))
        if env.robot.collision and not collision:
            collision = True
            collision_step = steps
        if on_step is not None:
            on_step(steps)

    final_dist = float(np.linalg.norm(pose[:2] - end_xy))
    success = (final_dist < settings.arrive_threshold) and not collision
    med, p95 = _ms_stats(step_ms)
    # the first call of an episode may include jit compilation: report it apart as well
    med_w, p95_w = _ms_stats(step_ms[1:])
    ep = {
        "seed": int(seed),
        "success": bool(success),
        "collision": bool(collision),
        "timeout": bool(not success and not collision),
        "steps": int(steps),
        "collision_step": collision_step,
        "path_length_m": round(path_length, 4),
        "min_clearance_m": round(float(min_clear), 4) if math.isfinite(min_clear) else None,
        "final_distance_m": round(final_dist, 4),
        "controller_arrived": ctrl_arrived,
        "stopped_steps": int(stopped_steps),
        "stall_break_steps": int(break_steps),
        "phantom_returns": int(phantom_returns),
        "step_ms_median": med,
        "step_ms_p95": p95,
        "step_ms_first": step_ms[0] if step_ms else None,
        "step_ms_median_after_first": med_w,
        "step_ms_p95_after_first": p95_w,
        "route_length_m": round(_polyline_length(full_route.waypoints), 3),
        **score.metrics(),
    }
    if shadow_scores:
        ep["shadow_perception"] = {k: v.metrics() for k, v in shadow_scores.items()}
    if trajectory is not None:
        ep["trajectory"] = trajectory
        ep["route"] = np.round(full_route.waypoints[:, :2], 3).tolist()
        ep["obstacles"] = start_outlines
    ep["_step_ms"] = step_ms  # pooled by summarize(); dropped from the JSON by run_episodes()
    return ep


def versions() -> dict[str, str | None]:
    """Versions of what decides an episode's floating-point path (for the report's settings)."""
    from importlib import metadata  # noqa: PLC0415
    import platform  # noqa: PLC0415

    out: dict[str, Any] = {"python": platform.python_version()}
    for pkg in _VERSIONED:
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    out["constraints_mismatch"] = constraints_mismatch(out)
    return out


_VERSIONED = ("ir-sim", "jax", "jaxlib", "numpy", "shapely", "scipy", "flax", "optax", "mujoco",
              "mujoco-mjx", "scikit-learn")
CONSTRAINTS = Path(__file__).resolve().parents[2] / "constraints.txt"


def constraints_mismatch(installed: Mapping[str, Any], path: Path = CONSTRAINTS) -> dict | None:
    """``{package: [installed, pinned]}`` where the installed version differs from the project's
    lock (``constraints.txt``, which the README's install commands use); ``{}`` when all match,
    ``None`` when the lock is not there (an installed, non-editable package)."""
    try:
        lines = path.read_text().splitlines()
    except OSError:
        return None
    pins = {}
    for ln in lines:
        ln = ln.split("#", 1)[0].strip()
        if "==" in ln:
            name, ver = ln.split("==", 1)
            pins[name.strip().lower().replace("_", "-")] = ver.strip()
    return {k: [v, pins[k]] for k, v in installed.items()
            if k in pins and v is not None and v != pins[k]}


def cpu_name() -> str | None:
    """The CPU model and its widest SIMD set (XLA compiles for the host, so episodes, chaotic as
    they are, can differ between machines), or None where /proc/cpuinfo is absent."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return None
    model = next((ln.split(":", 1)[1].strip() for ln in text.splitlines() if ln.startswith("model name")), "?")
    flags = next((ln.split(":", 1)[1].split() for ln in text.splitlines() if ln.startswith("flags")), [])
    simd = next((f for f in ("avx512f", "avx2", "avx", "sse4_2") if f in flags), "?")
    return f"{model} ({simd})"


def _polyline_length(w: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(w[:, :2], axis=0), axis=1)))


def _ci(k: int, n: int):
    ci = wilson_interval(k, n, 0.95)
    return None if ci is None else [round(ci[0], 4), round(ci[1], 4)]


def summarize(episodes: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Aggregates episode dicts: success/collision/timeout counts (with Wilson 95 % intervals of
    the success and collision rates), path lengths, step times."""
    n = len(episodes)
    succ = [e for e in episodes if e["success"]]
    pooled = [ms for e in episodes for ms in e.get("_step_ms", [])]
    med, p95 = _ms_stats(pooled)
    clear = [e["min_clearance_m"] for e in episodes if e["min_clearance_m"] is not None]
    tracking = _tracking_summary(episodes)
    n_coll = sum(bool(e["collision"]) for e in episodes)
    out = {
        "episodes": n,
        "success": len(succ),
        "success_rate": (len(succ) / n) if n else None,
        # Wilson 95 % intervals (mfneupan_jax.sim.stats): ten seeds say little
        "success_rate_ci95": _ci(len(succ), n),
        "collision": n_coll,
        "collision_rate_ci95": _ci(n_coll, n),
        "timeout": sum(bool(e["timeout"]) for e in episodes),
        "path_length_m_median_of_successes": (
            float(np.median([e["path_length_m"] for e in succ])) if succ else None
        ),
        "steps_median_of_successes": float(np.median([e["steps"] for e in succ])) if succ else None,
        "min_clearance_m_min": float(min(clear)) if clear else None,
        "step_ms_median": med,
        "step_ms_p95": p95,
        "velocity_rmse_mps_mean": tracking["velocity_rmse_mps_mean"],
        "id_switches_total": tracking["id_switches_total"],
        "phantom_returns_total": int(sum(e.get("phantom_returns", 0) for e in episodes)),
    }
    shadows = sorted({k for e in episodes for k in e.get("shadow_perception", {})})
    if shadows:
        out["shadow_perception"] = {k: _tracking_summary([e["shadow_perception"][k] for e in episodes
                                                          if k in e.get("shadow_perception", {})])
                                    for k in shadows}
    return out


def _tracking_summary(metrics: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Episode means of the RMSEs and the total of identity switches."""
    def mean(key):
        v = [m[key] for m in metrics if m.get(key) is not None]
        return float(np.mean(v)) if v else None

    ids = [m["id_switches"] for m in metrics if m.get("id_switches") is not None]
    return {
        "velocity_rmse_mps_mean": mean("velocity_rmse_mps"),
        "velocity_rmse_moving_mps_mean": mean("velocity_rmse_moving_mps"),
        "id_switches_total": int(sum(ids)) if ids else None,
    }


def run_episodes(
    world_path: str | os.PathLike,
    controller_factory: Callable[[], Controller],
    seeds: Sequence[int],
    route: Route | None = None,
    settings: EpisodeSettings = EpisodeSettings(),
    on_episode: Callable[[dict], None] | None = None,
    on_step: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """Runs one episode per seed (one controller, reset per episode) -> {episodes, summary}.

    ``controller_factory()`` is called once; the controller is reset at the start of each
    episode, so jit caches carry over between episodes.
    """
    controller = controller_factory()
    episodes = []
    for seed in seeds:
        ep = run_episode(world_path, controller, int(seed), route, settings, on_step)
        episodes.append(ep)
        if on_episode is not None:
            on_episode(ep)
    summary = summarize(episodes)
    for ep in episodes:
        ep.pop("_step_ms", None)
    return {"episodes": episodes, "summary": summary}


_TABLE_COLS = (
    ("seed", "seed", "{}"),
    ("success", "ok", "{}"),
    ("collision", "coll", "{}"),
    ("steps", "steps", "{}"),
    ("path_length_m", "path_m", "{:.2f}"),
    ("min_clearance_m", "clear_m", "{:.3f}"),
    ("final_distance_m", "end_dist_m", "{:.3f}"),
    ("step_ms_median", "ms_med", "{:.2f}"),
    ("step_ms_p95", "ms_p95", "{:.2f}"),
)


def table_rows(report: Mapping[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Header and formatted rows of the per-episode table (also used for the CSV)."""
    header = [c[1] for c in _TABLE_COLS]
    rows = []
    for e in report["episodes"]:
        row = []
        for key, _, fmt in _TABLE_COLS:
            v = e.get(key)
            row.append("-" if v is None else (fmt.format(v) if not isinstance(v, bool) else str(int(v))))
        rows.append(row)
    return header, rows


def format_table(report: Mapping[str, Any]) -> str:
    """A fixed-width text table of the episodes followed by the summary line."""
    header, rows = table_rows(report)
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(header, widths))]
    lines += ["  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in rows]
    s = report["summary"]

    def f(v, fmt="{:.2f}"):
        return "-" if v is None else fmt.format(v)

    ci = s.get("success_rate_ci95")
    ci_txt = f" (95% CI {ci[0]:.2f}-{ci[1]:.2f})" if ci else ""
    lines.append(
        f"success {s['success']}/{s['episodes']}{ci_txt}  collision {s['collision']}  timeout {s['timeout']}"
        f"  path_m(median, successes) {f(s['path_length_m_median_of_successes'])}"
        f"  step_ms median {f(s['step_ms_median'])} p95 {f(s['step_ms_p95'])}"
        f"  min clearance {f(s['min_clearance_m_min'], '{:.3f}')} m"
    )
    shadows = s.get("shadow_perception") or {}
    if s.get("velocity_rmse_mps_mean") is not None or shadows:
        rows = [("(planner)", _tracking_summary(report["episodes"])), *sorted(shadows.items())]
        w = max(len(r[0]) for r in rows)
        lines.append("tracking (episode means" + ("; shadows watch the planner's scans):" if shadows else "):"))
        lines.append(f"  {'perception'.ljust(w)}  rmse_mps  rmse_moving_mps  id_switches")
        for k, m in rows:
            lines.append(f"  {k.ljust(w)}  {f(m['velocity_rmse_mps_mean'], '{:.3f}'):>8}"
                         f"  {f(m['velocity_rmse_moving_mps_mean'], '{:.3f}'):>15}"
                         f"  {f(m['id_switches_total'], '{}'):>11}")
    return "\n".join(lines)
