"""Robot geometry (convex polygon) and differential-drive (unicycle) kinematics.

Notation
--------
Frames: the *robot frame* has its origin at the robot's reference point and its x axis along
the heading; the *world frame* is the simulator's. A pose is ``s = [x, y, theta]`` (world frame),
a control is ``u = [v, w]`` (linear speed m/s, angular speed rad/s).

Geometry: the robot body is the convex polygon ``{p : G p <= h}`` in the robot frame, with
``G: (E, 2)`` unit outward edge normals and ``h: (E,)`` offsets (``h > 0`` because the origin lies
inside). ``E`` is the number of edges.

Kinematics (continuous):  ``x' = v cos th, y' = v sin th, th' = w``.
Discrete (forward Euler, step ``dt``): ``s_{k+1} = s_k + dt f(s_k, u_k)``.
Linearization about a nominal ``(s_bar_k, u_bar_k)``::

    s_{k+1} ~= A_k s_k + B_k u_k + c_k
    A_k = I + dt [[0, 0, -v_bar sin th_bar], [0, 0, v_bar cos th_bar], [0, 0, 0]]
    B_k = dt [[cos th_bar, 0], [sin th_bar, 0], [0, 1]]
    c_k = dt [v_bar th_bar sin th_bar, -v_bar th_bar cos th_bar, 0]

which is exact at the nominal point: ``A s_bar + B u_bar + c = s_bar + dt f(s_bar, u_bar)``.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import jax.numpy as jnp
import numpy as np

__all__ = [
    "Robot",
    "make_robot",
    "rectangle_vertices",
    "polygon_halfspaces",
    "point_polygon_distance",
    "unicycle_step",
    "rollout",
    "linearize",
    "rotation",
    "to_robot_frame",
]


def rectangle_vertices(length: float, width: float) -> np.ndarray:
    """Counter-clockwise vertices of a ``length`` (along x) by ``width`` rectangle centred at 0."""
    if not (np.isfinite(length) and np.isfinite(width)) or length <= 0 or width <= 0:
        raise ValueError(f"rectangle needs positive finite length and width, got {length}, {width}")
    hl, hw = 0.5 * float(length), 0.5 * float(width)
    return np.array([[-hl, -hw], [hl, -hw], [hl, hw], [-hl, hw]], dtype=np.float64)


def polygon_halfspaces(vertices) -> tuple[np.ndarray, np.ndarray]:
    """Half-space form ``G p <= h`` of a convex polygon.

    Args:
      vertices: ``(E, 2)`` array, clockwise or counter-clockwise, no repeated closing vertex.

    Returns:
      ``G: (E, 2)`` unit outward normals and ``h: (E,)``, ordered like the counter-clockwise edges.

    Raises:
      ValueError: fewer than 3 vertices, non-finite values, repeated or collinear vertices
        (degenerate), a non-convex polygon, or one that does not contain the origin strictly.
    """
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 2:
        raise ValueError(f"vertices must have shape (E, 2), got {v.shape}")
    if v.shape[0] < 3:
        raise ValueError(f"a polygon needs at least 3 vertices, got {v.shape[0]}")
    if not np.all(np.isfinite(v)):
        raise ValueError("vertices contain NaN or inf")
    nxt = np.roll(v, -1, axis=0)
    edges = nxt - v
    lengths = np.linalg.norm(edges, axis=1)
    if np.any(lengths < 1e-9):
        raise ValueError("degenerate polygon: repeated vertices")
    area2 = float(np.sum(v[:, 0] * nxt[:, 1] - nxt[:, 0] * v[:, 1]))
    if abs(area2) < 1e-12:
        raise ValueError("degenerate polygon: zero area")
    if area2 < 0:  # make counter-clockwise
        v = v[::-1].copy()
        nxt = np.roll(v, -1, axis=0)
        edges = nxt - v
        lengths = np.linalg.norm(edges, axis=1)
    e_next = np.roll(edges, -1, axis=0)
    cross = edges[:, 0] * e_next[:, 1] - edges[:, 1] * e_next[:, 0]
    scale = lengths * np.roll(lengths, -1)
    if np.any(cross / scale < -1e-9):
        raise ValueError("polygon is not convex")
    if np.any(np.abs(cross / scale) <= 1e-9):
        raise ValueError("degenerate polygon: collinear consecutive vertices")
    # Outward normal of a CCW edge (dx, dy) is (dy, -dx).
    G = np.stack([edges[:, 1], -edges[:, 0]], axis=1) / lengths[:, None]
    h = np.sum(G * v, axis=1)
    if np.any(h <= 1e-9):
        raise ValueError("the polygon must contain the robot's origin strictly inside")
    return G, h


@dataclasses.dataclass(frozen=True)
class Robot:
    """A convex polygon robot; hashable, so it can be a static argument of ``jax.jit``.

    Attributes:
      vertices: counter-clockwise vertices in the robot frame, as a tuple of ``(x, y)`` pairs.
    """

    vertices: tuple[tuple[float, float], ...]

    def __post_init__(self):
        polygon_halfspaces(self.vertices)  # validates

    @property
    def num_edges(self) -> int:
        return len(self.vertices)

    @property
    def G(self) -> np.ndarray:
        return polygon_halfspaces(self.vertices)[0]

    @property
    def h(self) -> np.ndarray:
        return polygon_halfspaces(self.vertices)[1]

    @property
    def vertex_array(self) -> np.ndarray:
        return np.asarray(self.vertices, dtype=np.float64)

    @property
    def circumradius(self) -> float:
        return float(np.max(np.linalg.norm(self.vertex_array, axis=1)))


def make_robot(
    vertices: Sequence[Sequence[float]] | None = None,
    length: float | None = None,
    width: float | None = None,
) -> Robot:
    """Builds a :class:`Robot` from ``vertices`` or from ``length``/``width`` (a rectangle).

    The rectangle is centred at the robot origin with ``length`` along the heading, like the
    reference's diff robot (default 1.6 m x 2.0 m).
    """
    if vertices is not None and (length is not None or width is not None):
        raise ValueError("give either vertices or length/width, not both")
    if vertices is None:
        if length is None or width is None:
            raise ValueError("a robot needs vertices, or both length and width")
        v = rectangle_vertices(length, width)
    else:
        v = np.asarray(vertices, dtype=np.float64)
        polygon_halfspaces(v)  # validate before reordering
        if v.ndim == 2 and v.shape[0] >= 3:
            nxt = np.roll(v, -1, axis=0)
            if np.sum(v[:, 0] * nxt[:, 1] - nxt[:, 0] * v[:, 1]) < 0:
                v = v[::-1]
    return Robot(vertices=tuple((float(a), float(b)) for a, b in v))


def point_polygon_distance(points, vertices) -> np.ndarray:
    """Exact Euclidean distance from points to a convex polygon (0 inside), in numpy float64.

    An independent reference used by tests and by DUNE validation: the minimum over edges of the
    point-to-segment distance, set to 0 for points inside.
    """
    p = np.asarray(points, dtype=np.float64)
    v = np.asarray(vertices, dtype=np.float64)
    a = v[None, :, :]
    b = np.roll(v, -1, axis=0)[None, :, :]
    ab = b - a
    ap = p[:, None, :] - a
    t = np.clip(np.sum(ap * ab, -1) / np.sum(ab * ab, -1), 0.0, 1.0)
    closest = a + t[..., None] * ab
    dist = np.min(np.linalg.norm(p[:, None, :] - closest, axis=-1), axis=1)
    G, h = polygon_halfspaces(v)
    inside = np.all(p @ G.T - h <= 0.0, axis=1)
    return np.where(inside, 0.0, dist)


def rotation(theta):
    """2-D rotation matrices ``R(theta)`` of shape ``theta.shape + (2, 2)`` (robot -> world)."""
    c, s = jnp.cos(theta), jnp.sin(theta)
    return jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)


def to_robot_frame(world, s_bar):
    """``world: (T+1, N, 2)`` -> robot frame at each ``s_bar_t``: ``R_t^T (o - p_t)``."""
    R = rotation(s_bar[:, 2])  # (T+1, 2, 2)
    return jnp.einsum("tji,tnj->tni", R, world - s_bar[:, None, :2])


def unicycle_step(s, u, dt):
    """One forward-Euler step of the unicycle: ``s: (..., 3)``, ``u: (..., 2)``."""
    th = s[..., 2]
    v, w = u[..., 0], u[..., 1]
    return s + dt * jnp.stack([v * jnp.cos(th), v * jnp.sin(th), w], axis=-1)


def rollout(s0, u, dt):
    """States ``(T+1, 3)`` from ``s0: (3,)`` under controls ``u: (T, 2)`` (nonlinear model)."""

    def body(s, uk):
        s_next = unicycle_step(s, uk, dt)
        return s_next, s_next

    import jax

    _, traj = jax.lax.scan(body, s0, u)
    return jnp.concatenate([s0[None], traj], axis=0)


def linearize(s_bar, u_bar, dt):
    """Discrete linearization about a nominal trajectory.

    Args:
      s_bar: ``(T, 3)`` nominal states ``s_bar_0..s_bar_{T-1}``.
      u_bar: ``(T, 2)`` nominal controls.
      dt: step in seconds.

    Returns:
      ``A: (T, 3, 3)``, ``B: (T, 3, 2)``, ``c: (T, 3)`` with
      ``s_{k+1} = A_k s_k + B_k u_k + c_k``.
    """
    th = s_bar[..., 2]
    v = u_bar[..., 0]
    c, s = jnp.cos(th), jnp.sin(th)
    zeros = jnp.zeros_like(th)
    ones = jnp.ones_like(th)
    A = jnp.stack(
        [
            jnp.stack([ones, zeros, -dt * v * s], -1),
            jnp.stack([zeros, ones, dt * v * c], -1),
            jnp.stack([zeros, zeros, ones], -1),
        ],
        -2,
    )
    B = jnp.stack(
        [
            jnp.stack([dt * c, zeros], -1),
            jnp.stack([dt * s, zeros], -1),
            jnp.stack([zeros, dt * ones], -1),
        ],
        -2,
    )
    cvec = jnp.stack([dt * v * th * s, -dt * v * th * c, zeros], -1)
    return A, B, cvec
