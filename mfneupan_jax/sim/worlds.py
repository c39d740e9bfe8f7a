"""IR-SIM world YAMLs as pure-JAX scenes: shapes, random placement, RVO movers, an exact lidar.

One scenario format, two simulators: :func:`load_world` reads the same YAML that
:mod:`mfneupan_jax.sim.irsim_env` hands to IR-SIM and returns a static :class:`WorldSpec`;
:func:`sample_scene` draws one scene from it with a ``jax.random`` key (``vmap`` over keys for a
batch); :func:`step_obstacles` moves the obstacles one control period; :func:`lidar_scan` casts
the robot's lidar exactly against the shapes; :func:`robot_clearance` is the exact distance
between the robot polygon and every obstacle. :mod:`mfneupan_jax.sim.mjx_world` closes the loop
with the planner and ``mjx.step``.

What is read from the YAML
--------------------------
* ``world``: ``step_time``, ``collision_mode`` (``stop``: every object stops on contact;
  ``unobstructed_obstacles``: only the robot does; ``unobstructed``: nothing stops).
* ``robot[0]``: ``shape`` (``rectangle`` length x width centred on the pose, or ``polygon``
  vertices), ``state``, ``goal``, the first ``lidar2d`` sensor (``range_max``, ``angle_range``,
  ``number``, ``offset``).
* ``obstacle`` groups: ``number``, ``distribution`` (``manual`` states, or ``random`` in
  ``range_low``..``range_high`` with ``min_distance`` between centres), ``shape`` (one dict or a
  list, padded with its last entry as IR-SIM does: ``circle`` with ``radius`` or
  ``random_shape``/``radius_range``; ``rectangle``; ``polygon`` with ``vertices`` or
  ``random_shape`` and ``avg_radius_range``, ``irregularity_range``, ``spikeyness_range``,
  ``num_vertices_range``, ``is_convex``), ``kinematics`` (``omni`` or ``diff``), ``behavior``
  (``rvo`` or ``dash``, with ``vxmax``, ``vymax``, ``acce``, ``factor``, ``neighbor_threshold``,
  ``range_low``/``range_high``, ``wander``), ``vel_min``/``vel_max`` and ``goal_threshold``.
  Anything else (``plot``, ``description``, ...) is ignored; an unknown shape, behaviour,
  kinematics, distribution or collision mode is an error.

Shapes
------
Every obstacle is a polygon of ``V`` vertices in its own frame (fewer vertices are padded by
repeating the last, a zero-length edge) plus a radius ``r``: a circle is ``V`` copies of its
centre with ``r > 0``, a polygon has ``r = 0``. Random polygons follow the star-polygon recipe
IR-SIM documents (angle steps ``U(2 pi / n (1 - irr), 2 pi / n (1 + irr))`` normalised to a full
turn, radii ``clip(N(R, spike R), 0, 2 R)``); ``is_convex`` draws them with ``spike = 0``, so the
vertices lie on a circle in angle order (convex).

Movers (RVO, the reciprocal velocity obstacle)
----------------------------------------------
Each mover ``a`` with neighbours ``m`` (every other object, the robot included, whose centre lies
within ``neighbor_threshold`` of ``a``, the nearest ``max_neighbours`` of them; radii are each
shape's bounding radius + 0.1 m) picks its
velocity from a grid of step 0.05 m/s within ``acce`` of its current one (clipped to
``|v_x| <= vxmax``, ``|v_y| <= vymax``). The RVO of ``m`` is the cone with apex
``(v_a + v_m) / 2`` around the direction from ``a`` to ``m``, of half-angle
``asin((r_a + r_m) / max(d, r_a + r_m))``. The desired velocity points at the goal with the
components of ``vel_max`` (0 within 0.1 m of it). A candidate outside every cone that is nearest
the desired velocity wins; when none is outside, the one minimising
``factor / t_c + |v - v_des|`` with ``t_c = sqrt(max(d^2 - (r_a + r_m)^2, 0)) / |2 v - v_a - v_m|``
(the nearest neighbour's time to collision). ``omni`` movers take that velocity (clipped to
``vel_min``..``vel_max`` in their frame); ``diff`` movers turn it into ``(v, w)`` with
``w = -wrap(th - angle(v)) / 0.2`` (clipped to 1.5 rad/s, 0 within 0.1 rad) and
``v = max(|v| cos(th - angle(v)), 0)``, turning in place towards the goal when the choice is
zero and nobody is near. ``dash`` movers drive at the desired velocity. A mover within
``goal_threshold`` of its goal draws a new one in ``range_low``..``range_high`` when ``wander``.
All movers decide from the states at the start of the step (IR-SIM updates them one after the
other); with ``collision_mode: stop`` a mover touching another object stands still from then on.
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import yaml

__all__ = [
    "LidarSpec", "ObjectSpec", "WorldSpec", "Scene", "ObstacleState", "load_world", "spec_from_dict",
    "sample_scene", "init_obstacles", "obstacle_arrays", "outlines", "world_shapes", "step_obstacles",
    "lidar_scan", "robot_clearance", "shape_clearance", "ray_cast",
]

_COLLISION_MODES = ("stop", "unobstructed_obstacles", "unobstructed")
_GRID_STEP = 0.05  # m/s between RVO candidate velocities
_RADIUS_EXTEND = 0.1  # m added to each object's radius in the RVO
_DESIRED_STOP = 0.1  # m from the goal within which the desired velocity is 0


@dataclasses.dataclass(frozen=True)
class LidarSpec:
    range_max: float = 10.0
    angle_range: float = math.pi
    number: int = 100
    offset: tuple = (0.0, 0.0, 0.0)

    @property
    def beam_angles(self) -> np.ndarray:
        """``(B,)`` beam angles in the sensor frame (ends included)."""
        if self.number == 1:
            return np.zeros(1)
        return np.linspace(-self.angle_range / 2, self.angle_range / 2, self.number)


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    """One obstacle as the YAML describes it (hashable; random parts are drawn per scene).

    ``shape`` is a tuple of sorted ``(key, value)`` pairs of the YAML shape dict; ``state`` and
    ``goal`` are manual poses or ``None`` (drawn from ``place_low``..``place_high``).
    """

    shape: tuple
    state: tuple | None
    goal: tuple | None
    place_low: tuple
    place_high: tuple
    min_distance: float
    group: int
    behavior: str  # "static", "rvo" or "dash"
    kinematics: str  # "omni", "diff" or "static"
    vmax: tuple = (1.5, 1.5)  # RVO grid bounds (vxmax, vymax)
    acce: float = 1.0
    factor: float = 1.0
    neighbor_threshold: float = 3.0
    wander: bool = False
    goal_low: tuple = (0.0, 0.0)
    goal_high: tuple = (10.0, 10.0)
    vel_min: tuple = (-1.0, -1.0)
    vel_max: tuple = (1.0, 1.0)
    goal_threshold: float = 0.1


@dataclasses.dataclass(frozen=True)
class WorldSpec:
    """A world YAML, parsed (hashable: a static argument of the jitted rollout)."""

    dt: float
    collision_mode: str
    robot_vertices: tuple  # ((x, y), ...) robot polygon in its own frame
    robot_start: tuple  # (x, y, th)
    robot_goal: tuple | None  # (x, y, th)
    lidar: LidarSpec
    objects: tuple  # ObjectSpec per obstacle
    max_vertices: int
    source: str = ""
    circle_segments: int = 0  # 0: exact circles; k > 0: k-gons (IR-SIM's shapely circles: 64)
    max_neighbours: int = 6  # RVO neighbours per mover (the nearest within its threshold)

    @property
    def num_obstacles(self) -> int:
        return len(self.objects)

    @property
    def robot_radius(self) -> float:
        v = np.asarray(self.robot_vertices)
        return float(np.max(np.linalg.norm(v - v.mean(0), axis=1)))


class Scene(NamedTuple):
    """One drawn scene (arrays; a leading batch axis under ``vmap``).

    ``local``: ``(n, V, 2)`` each obstacle's vertices in its frame; ``radius`` ``(n,)`` (circles
    > 0); ``pose`` ``(n, 3)`` start poses; ``goal`` ``(n, 2)``; ``key``: the movers' key (new
    goals).
    """

    local: jax.Array
    radius: jax.Array
    pose: jax.Array
    goal: jax.Array
    key: jax.Array


class ObstacleState(NamedTuple):
    """The obstacles during an episode: poses, world velocities, goals, stop flags, key."""

    pose: jax.Array  # (n, 3)
    vel: jax.Array  # (n, 2) world velocity during the last step
    goal: jax.Array  # (n, 2)
    stopped: jax.Array  # (n,) bool
    key: jax.Array
    overflow: jax.Array  # int: mover-steps with more RVO neighbours in range than max_neighbours


# ---------------------------------------------------------------------------------------------
# Parsing
# ---------------------------------------------------------------------------------------------


def _pad_list(value, number: int) -> list:
    """IR-SIM's rule: a dict or a list of numbers is shared; any other list is one per object,
    padded with its last entry (or cut)."""
    if not isinstance(value, list) or not value or all(isinstance(x, (int, float)) for x in value):
        return [value] * number
    out = list(value) + [value[-1]] * max(number - len(value), 0)
    return out[:number]


def _pose3(v, where: str) -> tuple:
    a = [float(x) for x in v]
    if len(a) == 2:
        a.append(0.0)
    if len(a) < 3:
        raise ValueError(f"{where}: a pose needs [x, y] or [x, y, theta], got {v!r}")
    return tuple(a[:3])


def _shape_vertices(shape: dict) -> int:
    """Most vertices the shape can have."""
    name = shape.get("name")
    if name == "circle":
        return 1
    if name == "rectangle":
        return 4
    if name == "polygon":
        if shape.get("random_shape"):
            return int(shape.get("num_vertices_range", [4, 10])[1])
        if "vertices" not in shape:
            raise ValueError("polygon shape needs 'vertices' or random_shape: true")
        return len(shape["vertices"])
    raise ValueError(f"unknown obstacle shape {name!r}: circle, rectangle or polygon")


def _robot_vertices(shape: dict) -> tuple:
    name = shape.get("name", "rectangle")
    if name == "rectangle":
        length, width = float(shape.get("length", 1.0)), float(shape.get("width", 1.0))
        return ((-length / 2, -width / 2), (length / 2, -width / 2), (length / 2, width / 2),
                (-length / 2, width / 2))
    if name == "polygon" and "vertices" in shape:
        return tuple(tuple(float(c) for c in v) for v in shape["vertices"])
    raise ValueError(f"robot shape {name!r}: rectangle or polygon with vertices")


def spec_from_dict(doc: dict, source: str = "", circle_segments: int = 0,
                   max_neighbours: int = 6) -> WorldSpec:
    """:class:`WorldSpec` of a parsed world YAML (see the module docstring).

    ``circle_segments``: 0 casts the lidar against exact circles; ``k >= 3`` draws each circle
    as the ``k``-gon inscribed in it with a vertex at angle 0, as IR-SIM's shapely geometry does
    (``Point.buffer``: ``k = 64``), for step-for-step comparisons with IR-SIM (a 1.5 m circle's
    64-gon lies up to 1.8 mm inside it). ``max_neighbours``: each mover's RVO sees its nearest
    neighbours in range, at most this many (IR-SIM: all in range; the mover-steps with more are
    counted, ``ObstacleState.overflow``).
    """
    if int(max_neighbours) < 1:
        raise ValueError(f"max_neighbours must be >= 1, got {max_neighbours}")
    circle_segments = int(circle_segments)
    if circle_segments < 0 or 0 < circle_segments < 3:
        raise ValueError(f"circle_segments must be 0 (exact) or >= 3, got {circle_segments}")
    world = doc.get("world") or {}
    mode = str(world.get("collision_mode", "stop"))
    if mode not in _COLLISION_MODES:
        raise ValueError(f"{source}: collision_mode {mode!r} not in {_COLLISION_MODES}")
    robots = doc.get("robot") or []
    if isinstance(robots, dict):
        robots = [robots]
    if not robots:
        raise ValueError(f"{source}: the world has no robot")
    rob = robots[0]
    if (rob.get("kinematics") or {}).get("name", "diff") != "diff":
        raise ValueError(f"{source}: only a diff-drive robot is supported")
    lidar = next((s for s in rob.get("sensors") or [] if s.get("type") == "lidar2d"), None)
    if lidar is None:
        raise ValueError(f"{source}: the robot has no lidar2d sensor")
    lid = LidarSpec(range_max=float(lidar.get("range_max", 10.0)),
                    angle_range=float(lidar.get("angle_range", math.pi)),
                    number=int(lidar.get("number", 100)),
                    offset=_pose3(lidar.get("offset", [0, 0, 0]), f"{source}: lidar offset"))
    objects = []
    for g, group in enumerate(doc.get("obstacle") or []):
        n = int(group.get("number", 1))
        dist = group.get("distribution") or {"name": "manual"}
        dname = dist.get("name", "manual")
        shapes = _pad_list(group.get("shape", {"name": "circle", "radius": 0.2}), n)
        behaviors = _pad_list(group.get("behavior") or {}, n)
        kin = (group.get("kinematics") or {}).get("name")
        vel_min = tuple(float(x) for x in group.get("vel_min", [-1, -1]))
        vel_max = tuple(float(x) for x in group.get("vel_max", [1, 1]))
        if dname == "manual":
            states = _pad_list(group.get("state", [1, 1, 0]), n)
            goals = _pad_list(group.get("goal", [1, 9, 0]), n)
            low = high = (0.0, 0.0, 0.0)
            min_d = 0.0
        elif dname == "random":
            states = goals = [None] * n
            low = _pose3(dist.get("range_low", [0, 0, -math.pi]), f"{source}: range_low")
            high = _pose3(dist.get("range_high", [10, 10, math.pi]), f"{source}: range_high")
            min_d = float(dist.get("min_distance", 1.0))
        else:
            raise ValueError(f"{source}: obstacle distribution {dname!r}: manual or random")
        for i in range(n):
            shape, beh = dict(shapes[i]), behaviors[i] or {}
            if isinstance(beh, list):
                beh = beh[0] if beh else {}
            _shape_vertices(shape)  # validates
            bname = beh.get("name") if beh else None
            if bname is None or kin is None:
                bname, k = "static", "static"
            elif bname not in ("rvo", "dash"):
                raise ValueError(f"{source}: obstacle behaviour {bname!r}: rvo or dash")
            elif kin not in ("omni", "diff"):
                raise ValueError(f"{source}: obstacle kinematics {kin!r}: omni or diff")
            else:
                k = kin
            objects.append(ObjectSpec(
                shape=tuple(sorted((key, _freeze(v)) for key, v in shape.items())),
                state=None if states[i] is None else _pose3(states[i], f"{source}: obstacle state"),
                goal=None if goals[i] is None else _pose3(goals[i], f"{source}: obstacle goal"),
                place_low=low, place_high=high, min_distance=min_d, group=g, behavior=bname,
                kinematics=k,
                vmax=(float(beh.get("vxmax", 1.5)), float(beh.get("vymax", 1.5))),
                acce=float(beh.get("acce", 1.0)), factor=float(beh.get("factor", 1.0)),
                neighbor_threshold=float(beh.get("neighbor_threshold", 3.0)),
                wander=bool(beh.get("wander", False)),
                goal_low=tuple(float(x) for x in beh.get("range_low", [0, 0])[:2]),
                goal_high=tuple(float(x) for x in beh.get("range_high", [10, 10])[:2]),
                vel_min=vel_min, vel_max=vel_max,
                goal_threshold=float(group.get("goal_threshold", 0.1)),
            ))
    if not objects:
        raise ValueError(f"{source}: the world has no obstacles")
    V = max(max(_shape_vertices(dict(o.shape)) for o in objects), 2)
    if circle_segments and any(dict(o.shape)["name"] == "circle" for o in objects):
        V = max(V, circle_segments)
    goal = rob.get("goal")
    return WorldSpec(
        dt=float(world.get("step_time", 0.1)), collision_mode=mode,
        robot_vertices=_robot_vertices(rob.get("shape") or {}),
        robot_start=_pose3(rob.get("state", [0, 0, 0]), f"{source}: robot state"),
        robot_goal=None if goal is None else _pose3(goal, f"{source}: robot goal"),
        lidar=lid, objects=tuple(objects), max_vertices=V, source=source,
        circle_segments=circle_segments, max_neighbours=int(max_neighbours),
    )


def _freeze(v):
    if isinstance(v, list):
        return tuple(_freeze(x) for x in v)
    if isinstance(v, dict):
        return tuple(sorted((k, _freeze(x)) for k, x in v.items()))
    return v


def load_world(path: str | os.PathLike, circle_segments: int = 0, max_neighbours: int = 6) -> WorldSpec:
    """Parses an IR-SIM world YAML (``ValueError`` for what this simulator cannot represent);
    ``circle_segments`` and ``max_neighbours`` as :func:`spec_from_dict`."""
    p = Path(path)
    doc = yaml.safe_load(p.read_text())
    if not isinstance(doc, dict):
        raise ValueError(f"{p}: not an IR-SIM world YAML")
    return spec_from_dict(doc, str(p), circle_segments, max_neighbours)


# ---------------------------------------------------------------------------------------------
# Drawing a scene
# ---------------------------------------------------------------------------------------------


def _random_polygon(key, shape: dict, V: int):
    """``(V, 2)`` star polygon around the origin (padded with its last vertex), see module doc."""
    k = jax.random.split(key, 7)
    u = lambda kk, rng: jax.random.uniform(kk, (), minval=rng[0], maxval=rng[1])  # noqa: E731
    lo, hi = (int(x) for x in shape.get("num_vertices_range", (4, 10)))
    n = jax.random.randint(k[0], (), lo, hi + 1)
    R = u(k[1], shape.get("avg_radius_range", (0.1, 1.0)))
    irr = u(k[2], shape.get("irregularity_range", (0.0, 1.0))) * 2 * math.pi / n
    spike = 0.0 if shape.get("is_convex") else u(k[3], shape.get("spikeyness_range", (0.0, 1.0)))
    idx = jnp.arange(V)
    live = idx < n
    steps = jax.random.uniform(k[4], (V,), minval=2 * math.pi / n - irr, maxval=2 * math.pi / n + irr)
    steps = jnp.where(live, steps, 0.0)
    steps = steps * (2 * math.pi / jnp.sum(steps))
    ang = jax.random.uniform(k[5], (), maxval=2 * math.pi) + jnp.concatenate(
        [jnp.zeros(1), jnp.cumsum(steps)[:-1]])
    rad = jnp.clip(R + spike * R * jax.random.normal(k[6], (V,)), 0.0, 2 * R)
    pts = jnp.stack([rad * jnp.cos(ang), rad * jnp.sin(ang)], -1)
    c = jnp.asarray(shape.get("center_range", (0, 0, 0, 0))[:2], jnp.float32)
    pts = pts + c[None]
    last = pts[n - 1]
    return jnp.where(live[:, None], pts, last[None])


def _draw_shape(key, shape: dict, V: int, circle_segments: int = 0):
    """``(local (V, 2), radius)`` of one obstacle."""
    name = shape.get("name")
    if name == "circle":
        if shape.get("random_shape"):
            lo, hi = shape.get("radius_range", (0.1, 1.0))
            r = jax.random.uniform(key, (), minval=lo, maxval=hi)
        else:
            r = jnp.asarray(float(shape.get("radius", 0.2)))
        c = jnp.asarray(shape.get("center", (0.0, 0.0))[:2], jnp.float32)
        if circle_segments:
            a = -2 * np.pi * np.arange(circle_segments) / circle_segments  # shapely's order
            ring = jnp.asarray(np.stack([np.cos(a), np.sin(a)], 1), jnp.float32)
            v = c[None] + r * ring
            v = jnp.concatenate([v, jnp.broadcast_to(v[-1:], (V - circle_segments, 2))], 0)
            return v, jnp.zeros((), jnp.float32)
        return jnp.broadcast_to(c, (V, 2)), r.astype(jnp.float32)
    if name == "rectangle":
        length, width = float(shape.get("length", 1.0)), float(shape.get("width", 1.0))
        v = np.array([[-length / 2, -width / 2], [length / 2, -width / 2], [length / 2, width / 2],
                      [-length / 2, width / 2]])
    elif shape.get("random_shape"):
        return _random_polygon(key, shape, V), jnp.zeros((), jnp.float32)
    else:
        v = np.asarray(shape["vertices"], np.float64).reshape(-1, 2)
    v = np.concatenate([v, np.repeat(v[-1:], V - len(v), 0)], 0)
    return jnp.asarray(v, jnp.float32), jnp.zeros((), jnp.float32)


def _place(key, spec: WorldSpec):
    """Start poses and goals ``((n, 3), (n, 2))``: manual ones as given, random ones uniform in
    their ranges with ``min_distance`` to the centres drawn before (16 tries; the last one
    stands otherwise)."""
    n = spec.num_obstacles
    tries = 16
    k_s, k_g = jax.random.split(key)
    low = jnp.asarray([o.place_low for o in spec.objects], jnp.float32)
    high = jnp.asarray([o.place_high for o in spec.objects], jnp.float32)
    manual = np.array([o.state is not None for o in spec.objects])
    fixed = jnp.asarray([o.state if o.state is not None else (0, 0, 0) for o in spec.objects], jnp.float32)
    fixed_goal = jnp.asarray([(o.goal or (0, 0, 0))[:2] for o in spec.objects], jnp.float32)
    min_d = jnp.asarray([o.min_distance for o in spec.objects], jnp.float32)
    group = np.array([o.group for o in spec.objects])
    same = jnp.asarray(group[:, None] == group[None, :])

    def draw(k):
        cand = jax.random.uniform(k, (n, tries, 3), minval=low[:, None], maxval=high[:, None])

        def body(i, placed):
            d = jnp.linalg.norm(cand[i, :, None, :2] - placed[None, :, :2], axis=-1)  # (tries, n)
            ok = jnp.all((d >= min_d[i]) | ~(same[i] & (jnp.arange(n) < i))[None], axis=1)
            j = jnp.where(ok.any(), jnp.argmax(ok), tries - 1)
            return placed.at[i].set(cand[i, j])

        return jax.lax.fori_loop(0, n, body, jnp.zeros((n, 3), jnp.float32))

    pose = jnp.where(jnp.asarray(manual)[:, None], fixed, draw(k_s))
    goal = jnp.where(jnp.asarray(manual)[:, None], fixed_goal, draw(k_g)[:, :2])
    return pose, goal


def sample_scene(key: jax.Array, spec: WorldSpec) -> Scene:
    """One scene of ``spec`` (pure; ``jax.vmap(lambda k: sample_scene(k, spec))`` for a batch)."""
    k_shape, k_place, k_move = jax.random.split(key, 3)
    keys = jax.random.split(k_shape, spec.num_obstacles)
    parts = [_draw_shape(keys[i], dict(o.shape), spec.max_vertices, spec.circle_segments)
             for i, o in enumerate(spec.objects)]
    local = jnp.stack([p[0] for p in parts])
    radius = jnp.stack([p[1] for p in parts])
    pose, goal = _place(k_place, spec)
    return Scene(local=local, radius=radius, pose=pose, goal=goal, key=k_move)


# ---------------------------------------------------------------------------------------------
# Geometry
# ---------------------------------------------------------------------------------------------


def _rot(th):
    c, s = jnp.cos(th), jnp.sin(th)
    return jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)


def world_shapes(local, pose):
    """``(n, V, 2)`` world vertices of shapes ``local`` at poses ``pose`` ``(n, 3)``."""
    return jnp.einsum("nij,nvj->nvi", _rot(pose[:, 2]), local) + pose[:, None, :2]


def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _edges(poly):
    """``(..., V, 2, 2)`` edges (start, end) of closed polygons ``(..., V, 2)``."""
    return jnp.stack([poly, jnp.roll(poly, -1, axis=-2)], -2)


def _point_segment(p, a, b):
    ab = b - a
    t = jnp.clip(jnp.sum((p - a) * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-12), 0.0, 1.0)
    return jnp.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def _segments_distance(a0, a1, b0, b1):
    """Distance between segments (0 where they cross), broadcasting."""
    d1, d2 = _cross(a1 - a0, b0 - a0), _cross(a1 - a0, b1 - a0)
    d3, d4 = _cross(b1 - b0, a0 - b0), _cross(b1 - b0, a1 - b0)
    cross = (d1 * d2 < 0) & (d3 * d4 < 0)
    d = jnp.minimum(jnp.minimum(_point_segment(a0, b0, b1), _point_segment(a1, b0, b1)),
                    jnp.minimum(_point_segment(b0, a0, a1), _point_segment(b1, a0, a1)))
    return jnp.where(cross, 0.0, d)


def _inside(p, poly):
    """Whether points ``p`` ``(..., 2)`` lie inside polygon ``poly`` ``(V, 2)`` (crossing number;
    zero-length edges count nothing)."""
    lead = (1,) * (p.ndim - 1) + (-1,)
    ax, ay = poly[:, 0].reshape(lead), poly[:, 1].reshape(lead)
    bx, by = jnp.roll(poly[:, 0], -1).reshape(lead), jnp.roll(poly[:, 1], -1).reshape(lead)
    px, py = p[..., None, 0], p[..., None, 1]
    straddle = (ay > py) != (by > py)
    dy = jnp.where(straddle, by - ay, 1.0)
    x = ax + (py - ay) * (bx - ax) / dy
    return (jnp.sum(straddle & (px < x), -1) % 2) == 1


def shape_clearance(pa, ra, pb, rb):
    """Exact clearance between two shapes (polygon ``(V, 2)`` world vertices + radius), negative
    inside; a circle is a degenerate polygon at its centre with ``r > 0``."""
    ea, eb = _edges(pa), _edges(pb)
    d = _segments_distance(ea[:, None, 0], ea[:, None, 1], eb[None, :, 0], eb[None, :, 1]).min()
    inside = _inside(pa, pb).any() | _inside(pb, pa).any()
    return jnp.where(inside, 0.0, d) - ra - rb


def robot_clearance(spec: WorldSpec, robot_pose, shapes, radius):
    """``(n,)`` clearance between the robot polygon at ``robot_pose`` and each obstacle."""
    rv = jnp.asarray(spec.robot_vertices, shapes.dtype)
    robot = rv @ _rot(robot_pose[2]).T + robot_pose[None, :2]
    return jax.vmap(lambda p, r: shape_clearance(robot, 0.0, p, r))(shapes, radius)


def ray_cast(origin, angles, shapes, radius, range_max: float):
    """Exact 2-D ray casting: ``(ranges (B,), owner (B,))`` of beams from ``origin`` along
    ``angles`` against ``shapes`` ``(n, V, 2)`` / ``radius`` ``(n,)``; no hit: ``range_max``
    and owner ``-1``. A beam that starts inside a shape returns 0."""
    u = jnp.stack([jnp.cos(angles), jnp.sin(angles)], -1)  # (B, 2)
    big = jnp.asarray(jnp.inf, shapes.dtype)
    # polygons: edges a -> b
    e = _edges(shapes)  # (n, V, 2, 2)
    a, b = e[..., 0, :], e[..., 1, :]
    ab = b - a
    ao = a - origin[None, None]  # (n, V, 2)
    den = _cross(u[:, None, None], ab[None])  # (B, n, V)
    ok_den = jnp.abs(den) > 1e-9
    den_s = jnp.where(ok_den, den, 1.0)
    t = _cross(ao[None], ab[None]) / den_s
    s = _cross(ao[None], u[:, None, None]) / den_s
    hit = ok_den & (t >= 0) & (s >= 0) & (s <= 1)
    t_poly = jnp.min(jnp.where(hit, t, big), -1)  # (B, n)
    inside_poly = _inside_any(origin, shapes)  # (n,)
    t_poly = jnp.where(inside_poly[None], 0.0, t_poly)
    # circles
    c = shapes[:, 0]
    w = origin[None] - c  # (n, 2)
    bw = u @ w.T  # (B, n)
    disc = bw**2 - (jnp.sum(w * w, -1) - radius**2)[None]
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    t1, t2 = -bw - sq, -bw + sq
    t_circ = jnp.where(disc < 0, big, jnp.where(t1 >= 0, t1, jnp.where(t2 >= 0, 0.0, big)))
    t_all = jnp.where((radius > 0)[None], t_circ, t_poly)  # (B, n)
    t_min = jnp.min(t_all, -1)
    owner = jnp.argmin(t_all, -1)
    got = t_min < range_max
    return jnp.where(got, t_min, range_max), jnp.where(got, owner, -1)


def _inside_any(p, shapes):
    return jax.vmap(lambda poly: _inside(p, poly))(shapes)


def lidar_scan(spec: WorldSpec, robot_pose, shapes, radius, obstacle_vel):
    """The robot's lidar: ``(points (B, 2) world, hit (B,), velocities (B, 2), owner (B,))``.

    Beams at the sensor mount (the YAML's ``offset``) return where their range is below
    ``range_max``; ``velocities`` are the true world velocities of the obstacle each hit.
    """
    lid = spec.lidar
    off = jnp.asarray(lid.offset, robot_pose.dtype)
    origin = robot_pose[:2] + _rot(robot_pose[2]) @ off[:2]
    ang = robot_pose[2] + off[2] + jnp.asarray(lid.beam_angles, robot_pose.dtype)
    rng, owner = ray_cast(origin, ang, shapes, radius, lid.range_max)
    hit = owner >= 0
    pts = origin[None] + rng[:, None] * jnp.stack([jnp.cos(ang), jnp.sin(ang)], -1)
    vel = jnp.where(hit[:, None], obstacle_vel[jnp.maximum(owner, 0)], 0.0)
    return jnp.where(hit[:, None], pts, 0.0), hit, vel, owner


# ---------------------------------------------------------------------------------------------
# Movers
# ---------------------------------------------------------------------------------------------


def _centroid(world_poly, radius):
    """Area centroid of each polygon (the centre of a circle)."""
    a, b = world_poly, jnp.roll(world_poly, -1, axis=-2)
    cr = _cross(a, b)
    area = 0.5 * jnp.sum(cr, -1)
    cx = jnp.sum((a + b) * cr[..., None], -2) / (6 * jnp.where(jnp.abs(area) > 1e-9, area, 1.0))[..., None]
    mean = jnp.mean(world_poly, -2)
    return jnp.where(((radius > 0) | (jnp.abs(area) <= 1e-9))[..., None], mean, cx)


def _bounding_radius(local, radius):
    """Each shape's radius about its centroid (circle: its radius)."""
    c = _centroid(local, radius)
    return jnp.where(radius > 0, radius, jnp.max(jnp.linalg.norm(local - c[:, None], axis=-1), -1))


def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def _spec_arrays(spec: WorldSpec):
    o = spec.objects
    f = lambda xs: jnp.asarray(np.asarray(xs, np.float32))  # noqa: E731
    return dict(
        moving=jnp.asarray(np.array([x.behavior != "static" for x in o])),
        rvo=jnp.asarray(np.array([x.behavior == "rvo" for x in o])),
        diff=jnp.asarray(np.array([x.kinematics == "diff" for x in o])),
        vmax=f([x.vmax for x in o]), acce=f([x.acce for x in o]), factor=f([x.factor for x in o]),
        thresh=f([x.neighbor_threshold for x in o]), wander=jnp.asarray(np.array([x.wander for x in o])),
        goal_low=f([x.goal_low for x in o]), goal_high=f([x.goal_high for x in o]),
        vel_min=f([x.vel_min for x in o]), vel_max=f([x.vel_max for x in o]),
        goal_thr=f([x.goal_threshold for x in o]),
    )


def init_obstacles(scene: Scene) -> ObstacleState:
    n = scene.pose.shape[0]
    return ObstacleState(pose=scene.pose, vel=jnp.zeros((n, 2), scene.pose.dtype), goal=scene.goal,
                         stopped=jnp.zeros((n,), bool), key=scene.key,
                         overflow=jnp.zeros((), jnp.int32))


def _axis_grid(cur, vmax, acce, K: int):
    """Candidate values along one axis (``K`` slots, mask) as the module docstring says."""
    low, high = jnp.maximum(cur - acce, -vmax), jnp.minimum(cur + acce, vmax)
    vals = low + _GRID_STEP * jnp.arange(K)
    live = vals < high
    empty = high <= low
    vals = jnp.where(empty, jnp.clip(cur, -vmax, vmax), vals)
    live = jnp.where(empty, jnp.arange(K) == 0, live)
    return vals, live


def _rvo_velocity(p, v, r, v_des, nb_p, nb_v, nb_r, nb_ok, vmax, acce, factor, K: int):
    """One mover's RVO choice (module docstring); ``nb_*`` are ``(m, ...)`` neighbours."""
    vx, mx = _axis_grid(v[0], vmax[0], acce, K)
    vy, my = _axis_grid(v[1], vmax[1], acce, K)
    cand = jnp.stack(jnp.meshgrid(vx, vy, indexing="ij"), -1).reshape(-1, 2)
    live = (mx[:, None] & my[None, :]).reshape(-1)
    rel = nb_p - p[None]
    dist = jnp.linalg.norm(rel, axis=-1)
    rr = r + nb_r
    d = jnp.maximum(dist, rr)
    half = jnp.arcsin(jnp.clip(rr / d, -1.0, 1.0))
    ang = jnp.arctan2(rel[:, 1], rel[:, 0])
    left = jnp.stack([jnp.cos(ang + half), jnp.sin(ang + half)], -1)
    right = jnp.stack([jnp.cos(ang - half), jnp.sin(ang - half)], -1)
    apex = (v[None] + nb_v) / 2
    rel_v = cand[:, None] - apex[None]  # (C, m, 2)
    inside = (_cross(left[None], rel_v) <= 0) & (_cross(right[None], rel_v) >= 0) & nb_ok[None]
    outside = live & ~inside.any(-1)
    dist_des = jnp.linalg.norm(cand - v_des[None], axis=-1)
    diff = jnp.sqrt(jnp.maximum(dist**2 - rr**2, 0.0))
    trans = jnp.linalg.norm(2 * cand[:, None] - v[None, None] - nb_v[None], axis=-1)
    tc = jnp.min(jnp.where(nb_ok[None], diff[None] / (trans + 1e-7), jnp.inf), -1)
    tc = jnp.where(tc == 0, 1e-4, tc)
    pen = jnp.where(jnp.isfinite(tc), factor / tc, 0.0) + dist_des
    best_out = jnp.argmin(jnp.where(outside, dist_des, jnp.inf))
    best_in = jnp.argmin(jnp.where(live, pen, jnp.inf))
    return cand[jnp.where(outside.any(), best_out, best_in)]


def _world_to_diff(th, vel, w_max=1.5, guarantee=0.2, tol=0.1, mini=0.02):
    speed = jnp.linalg.norm(vel)
    dth = _wrap(th - jnp.arctan2(vel[1], vel[0]))
    w = jnp.where(jnp.abs(dth) < tol, 0.0, jnp.clip(-dth / guarantee, -w_max, w_max))
    v = jnp.maximum(speed * jnp.cos(dth), 0.0)
    small = speed <= mini
    return jnp.where(small, 0.0, v), jnp.where(small, 0.0, w)


def step_obstacles(spec: WorldSpec, scene: Scene, state: ObstacleState, robot_pose, robot_vel):
    """The obstacles one control period on (module docstring), with the robot at ``robot_pose``
    moving at world velocity ``robot_vel`` as every mover's neighbour."""
    arr = _spec_arrays(spec)
    n = spec.num_obstacles
    dt = spec.dt
    dtype = state.pose.dtype
    # new goals of wanderers that arrived (IR-SIM: at the start of the next step)
    key, k_goal = jax.random.split(state.key)
    at_goal = jnp.linalg.norm(state.pose[:, :2] - state.goal, axis=-1) < arr["goal_thr"]
    fresh = jax.random.uniform(k_goal, (n, 2), minval=arr["goal_low"], maxval=arr["goal_high"])
    goal = jnp.where((at_goal & arr["wander"])[:, None], fresh, state.goal)
    # neighbour states: obstacles at their centroids, then the robot
    shapes = world_shapes(scene.local, state.pose)
    cen = _centroid(shapes, scene.radius)
    rad = _bounding_radius(scene.local, scene.radius) + _RADIUS_EXTEND
    rv = np.asarray(spec.robot_vertices)
    r_cen = robot_pose[:2] + _rot(robot_pose[2]) @ jnp.asarray(rv.mean(0), dtype)
    all_p = jnp.concatenate([cen, r_cen[None]], 0)
    all_v = jnp.concatenate([state.vel, robot_vel[None].astype(dtype)], 0)
    all_r = jnp.concatenate([rad, jnp.full((1,), spec.robot_radius + _RADIUS_EXTEND, dtype)])
    # desired velocities (vel_max components; diff: its speed on both axes)
    to_goal = goal - state.pose[:, :2]
    far = jnp.linalg.norm(to_goal, axis=-1) > _DESIRED_STOP
    bear = jnp.arctan2(to_goal[:, 1], to_goal[:, 0])
    sx = arr["vel_max"][:, 0]
    sy = jnp.where(arr["diff"], sx, arr["vel_max"][:, 1])
    v_des = jnp.where(far[:, None], jnp.stack([sx * jnp.cos(bear), sy * jnp.sin(bear)], -1), 0.0)
    K = int(math.ceil(2 * max(o.acce for o in spec.objects) / _GRID_STEP)) + 1
    idx = jnp.arange(n + 1)

    k_nb = min(spec.max_neighbours, n)

    def choose(i):
        others = idx != i
        d2 = jnp.sum((all_p - state.pose[i, None, :2]) ** 2, -1)
        ok = others & (d2 < arr["thresh"][i] ** 2)
        _, sel = jax.lax.top_k(jnp.where(ok, -d2, -jnp.inf), k_nb)  # the nearest in range
        v_rvo = _rvo_velocity(state.pose[i, :2], state.vel[i], rad[i], v_des[i], all_p[sel],
                              all_v[sel], all_r[sel], ok[sel], arr["vmax"][i], arr["acce"][i],
                              arr["factor"][i], K)
        over = arr["rvo"][i] & (jnp.sum(ok) > k_nb)
        return jnp.where(arr["rvo"][i], v_rvo, v_des[i]), ok.any(), over

    v_world, has_nb, over = jax.vmap(choose)(jnp.arange(n))
    th = state.pose[:, 2]
    # omni: body-frame clip, the heading is kept
    c, s = jnp.cos(th), jnp.sin(th)
    body = jnp.stack([c * v_world[:, 0] + s * v_world[:, 1], -s * v_world[:, 0] + c * v_world[:, 1]], -1)
    body = jnp.clip(body, arr["vel_min"], arr["vel_max"])
    omni_v = jnp.stack([c * body[:, 0] - s * body[:, 1], s * body[:, 0] + c * body[:, 1]], -1)
    # diff: (v, w) from the world velocity, turning in place when frozen alone
    v_d, w_d = jax.vmap(_world_to_diff)(th, v_world)
    _, w_turn = jax.vmap(_world_to_diff)(th, v_des)
    frozen = (v_d == 0) & (w_d == 0) & ~has_nb & arr["rvo"]
    w_d = jnp.where(frozen, w_turn, w_d)
    v_d = jnp.clip(v_d, arr["vel_min"][:, 0], arr["vel_max"][:, 0])
    w_d = jnp.clip(w_d, arr["vel_min"][:, 1], arr["vel_max"][:, 1])
    go = arr["moving"] & ~state.stopped
    diff_v = jnp.stack([v_d * c, v_d * s], -1)
    vel = jnp.where(arr["diff"][:, None], diff_v, omni_v)
    vel = jnp.where(go[:, None], vel, 0.0)
    new_th = jnp.where(arr["diff"] & go, _wrap(th + w_d * dt), th)
    pose = jnp.concatenate([state.pose[:, :2] + vel * dt, new_th[:, None]], -1)
    stopped = state.stopped
    if spec.collision_mode == "stop":
        shp = world_shapes(scene.local, pose)
        pair = jax.vmap(lambda pa, ra: jax.vmap(lambda pb, rb: shape_clearance(pa, ra, pb, rb))(
            shp, scene.radius))(shp, scene.radius)
        touch = (pair <= 0) & ~jnp.eye(n, dtype=bool)
        r_clear = robot_clearance(spec, robot_pose, shp, scene.radius)
        stopped = stopped | touch.any(-1) | (r_clear <= 0)
    return ObstacleState(pose=pose, vel=vel, goal=goal, stopped=stopped, key=key,
                         overflow=state.overflow + jnp.sum(over).astype(jnp.int32))


def obstacle_arrays(scene: Scene, state: ObstacleState) -> tuple:
    """``(world shapes (n, V, 2), radius (n,))`` of the obstacles now."""
    return world_shapes(scene.local, state.pose), scene.radius


def outlines(spec: WorldSpec, scene: Scene, state: ObstacleState | None = None) -> list[dict]:
    """Obstacle outlines of one scene as ``run_episode`` records them for the plots:
    ``{"static": bool, "outline": [[x, y], ...]}`` (closed; a circle as a 32-gon), numpy."""
    pose = scene.pose if state is None else state.pose
    shapes = np.asarray(world_shapes(scene.local, pose))
    rad = np.asarray(scene.radius)
    ring = np.linspace(0, 2 * np.pi, 33)
    out = []
    for poly, r, o in zip(shapes, rad, spec.objects):
        xy = (poly[0] + r * np.stack([np.cos(ring), np.sin(ring)], 1)) if r > 0 else np.concatenate([poly, poly[:1]])
        out.append({"static": o.behavior == "static", "outline": np.round(xy, 3).tolist()})
    return out
