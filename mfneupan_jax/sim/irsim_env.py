"""The IR-SIM adapter (the paper's 2-D simulator): scenes, routes, scans and obstacle geometry.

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

The episode loop is :mod:`mfneupan_jax.sim.episodes`, its metrics :mod:`mfneupan_jax.sim.metrics`,
the controllers :mod:`mfneupan_jax.sim.controllers`; this module is the adapter to IR-SIM: scenes,
routes, scans, obstacle geometry, and the host facts recorded with each result.

Route: ``[start pose] + ipath.waypoints`` of a ``reference_planner.yaml``-style file (the first
waypoint is dropped when it coincides with the start), or ``[start, env goal]`` without one.

min_clearance_m is the exact minimum Euclidean distance between the robot polygon and every
obstacle shape over the episode, from IR-SIM's shapely geometry (0 while in contact).

Phantom returns: IR-SIM 2.12.0's ray caster reports hits on a zero-length polygon edge (a
repeated vertex, which its ``random_shape`` polygons can have) for every beam, at the projection
of that vertex on the beam: points in free space, often centimetres from the sensor. By default
each return is checked against the obstacle shapes and a return on none is re-cast exactly.

IR-SIM is imported lazily so the rest of the library works without the ``irsim`` extra.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import logging
import math
import os
import random
import tempfile
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import yaml

__all__ = [
    "Route", "load_route", "build_route", "resolve_world", "world_tag", "with_lidar",
    "scan_to_world_points", "make_env", "versions", "cpu_name", "constraints_mismatch",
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
# Host facts recorded with each result
# --------------------------------------------------------------------------------------------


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
