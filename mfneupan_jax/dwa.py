"""DWA: the dynamic window approach (Fox, Burgard & Thrun 1997), the paper's classical baseline.

Notation
--------
Frames: inputs and outputs are in the *world frame*; the clearance of a point is measured in the
*robot frame* at each predicted pose, ``q = R(th)^T (o - p)``, against the robot polygon
``{q : G q <= h}`` (:mod:`mfneupan_jax.robot`). Shapes: ``N`` padded input points
(``max_input_points``), ``N_c = min(max_points, N)`` points kept for the collision check,
``C = v_samples * w_samples`` candidate controls, ``T`` steps of the horizon (``horizon``),
``E`` robot edges.

* ``pose: (3,)`` ``[x, y, th]``; ``points: (N, 2)`` with ``mask: (N,)``; an action
  ``u = [v, w]``; candidates ``U: (C, 2)``, their rollouts ``S: (C, T+1, 3)``.

One control step (:func:`step`)
-------------------------------
1. *Inputs*: non-finite points are masked out and zeroed. If more than ``N_c`` are valid, the
   ``N_c`` nearest the robot are kept (every dropped point is at least as far as every kept one).
2. *Route*: the progress ``sigma`` is the arc length of the robot's projection on the route
   (:func:`mfneupan_jax.path.project`, never decreasing); the goal is the carrot
   ``g = route(min(sigma + lookahead, L))``. Arrived: within ``arrive_threshold`` of the route end
   with ``L - sigma <= arrive_progress_margin``.
3. *Dynamic window* from the last action ``u_prev`` and ``a = max_accel``::

       V_d = [v_prev - a_v dt, v_prev + a_v dt] ∩ [-max_reverse_speed, v_cap]
       W_d = [w_prev - a_w dt, w_prev + a_w dt] ∩ [-max_speed[1], max_speed[1]]

   with ``v_cap = min(max_speed[0], ref_speed)``. The grid is ``v_samples`` evenly spaced speeds in
   ``V_d`` times ``w_samples`` turn rates in ``W_d`` (ends included; the sample nearest 0 is set to
   exactly 0 when 0 lies in the window, so stopping, turning in place and driving straight are
   candidates whenever the window allows them).
4. *Rollout*: each candidate is held constant over the horizon, ``s_k``, ``k = 0..T``, from the
   current pose: ``rollout_model="euler"`` (default) is the discrete unicycle that IR-SIM and
   :func:`mfneupan_jax.robot.unicycle_step` integrate, ``s_{k+1} = s_k + dt [v cos th_k, v sin
   th_k, w]``; ``"arc"`` is the continuous one in closed form, ``p(t) = p_0 + v t sinc(w t / 2)
   [cos(th_0 + w t / 2), sin(th_0 + w t / 2)]``. Both are vectorized over ``k``.
5. *Clearance*: ``c(U) = min_{k=1..T} min_i d(R(th_k)^T (o_i - p_k))`` with ``d`` the exact signed
   point-to-polygon distance (:func:`polygon_distance`: Euclidean outside, minus the depth inside,
   the values of :func:`mfneupan_jax.dune.polygon_clearance`), over the kept valid points;
   ``+inf`` without points. The polygon is checked at the rollout's poses, ``dt`` apart (not the
   swept area between them; the safety margin covers the difference). The current pose (``k =
   0``) is the same for every candidate and is left out (reported as ``min_clearance``).
6. *Admissible*: ``c >= safety_margin`` and ``|v| <= sqrt(2 a_v c)`` (the robot can brake to a
   stop within the clearance).
7. *Objective* (every term normalized to a fixed range, ``|term| <= 1``)::

       goal      = (|p_0 - g| - |p_T - g|) / (v_cap T dt)       progress towards the carrot
       clearance = clip(c, 0, clearance_cap) / clearance_cap
       velocity  = v / v_cap
       path      = 1 - min(e_T, deviation_cap) / deviation_cap   e_T: distance of p_T to the route
       J = w_goal goal + w_clearance clearance + w_velocity velocity + w_path path

   The action is the admissible ``argmax J``. If none is admissible, the safest candidate: the
   largest ``c`` (ties within 1 mm broken by ``J``). Arrived: the window's value nearest ``[0, 0]``
   (the strongest braking the window allows).

Differences from the textbook algorithm: the goal term (progress towards a carrot on the route,
measured at the end of the rollout) stands in for the heading term, which is ill-defined once a
rollout reaches the carrot; the path-deviation term follows the route like the other planners;
the clearance is the minimum over the whole rollout (the textbook uses the distance to the first
collision along the arc), which is more conservative; obstacles are taken as static (the points
of the current scan).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from typing import Any, Mapping, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from mfneupan_jax import path as path_lib
from mfneupan_jax.config import from_dict
from mfneupan_jax.robot import Robot, make_robot

__all__ = [
    "DWAWeights",
    "DWAConfig",
    "DWAGeometry",
    "DWAState",
    "DWAStats",
    "DWAOutput",
    "geometry",
    "make_path",
    "init_state",
    "dynamic_window",
    "control_grid",
    "rollout_controls",
    "polygon_distance",
    "rollout_clearance",
    "step",
    "step_jit",
    "DWAPlanner",
]

logger = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class DWAWeights:
    """Weights of the objective's normalized terms (module docstring, step 7)."""

    goal: float = 1.0
    clearance: float = 0.5
    velocity: float = 0.3
    path: float = 0.1


@dataclasses.dataclass(frozen=True)
class DWAConfig:
    """Static DWA settings (hashable: a static argument of ``jax.jit``).

    Attributes:
      step_time: ``dt`` (s), the control period and the rollout step.
      horizon: ``T``, rollout steps (predict time ``T dt``).
      max_speed: ``[v, w]`` upper bounds; ``-max_speed[1]`` is the lower bound of ``w``.
      max_reverse_speed: the lower bound of ``v`` is ``-max_reverse_speed`` (0: no reversing, the
        classical DWA).
      max_accel: ``[a_v, a_w]``; the window is ``u_prev +- max_accel dt``; ``a_v`` is also the
        braking deceleration of the admissibility test.
      v_samples, w_samples: grid size (static) of the candidates in the window (each >= 2).
      weights: :class:`DWAWeights`.
      clearance_cap: clearance (m) above which the clearance term is saturated.
      safety_margin: rollouts whose clearance falls below it (m) are inadmissible.
      deviation_cap: route deviation (m) above which the path term is saturated.
      ref_speed: cap on ``v`` (``v_cap = min(max_speed[0], ref_speed)``), like the other planners.
      lookahead: arc length (m) of the carrot ahead of the progress along the route.
      arrive_threshold: arrival distance (m) to the route end.
      arrive_progress_margin: arrival also needs the progress within this arc length of the end.
      rollout_model: ``"euler"`` (the simulator's discrete unicycle) or ``"arc"`` (continuous).
      max_input_points: ``N``, static padded input size of :class:`DWAPlanner` (beyond it the
        ``N`` points nearest the robot are kept).
      max_points: ``N_c``, points kept for the collision check (the nearest; static).
      path_interval: route sampling interval (m).
      path_max_points: static number of route samples (a longer route is an error).
      path_window: route samples searched ahead of the progress for the robot's projection.
    """

    step_time: float = 0.1
    horizon: int = 20
    max_speed: tuple[float, float] = (8.0, 3.0)
    max_reverse_speed: float = 0.0
    max_accel: tuple[float, float] = (8.0, 3.0)
    v_samples: int = 11
    w_samples: int = 21
    weights: DWAWeights = DWAWeights()
    clearance_cap: float = 1.0
    safety_margin: float = 0.1
    deviation_cap: float = 2.0
    ref_speed: float = 4.0
    lookahead: float = 16.0
    arrive_threshold: float = 0.1
    arrive_progress_margin: float = 1.0
    rollout_model: str = "euler"
    max_input_points: int = 512
    max_points: int = 128
    path_interval: float = 0.1
    path_max_points: int = 4096
    path_window: int = 40

    def __post_init__(self):
        if not self.step_time > 0 or self.horizon < 1:
            raise ValueError(f"step_time must be > 0 and horizon >= 1, got {self.step_time}, "
                             f"{self.horizon}")
        if len(self.max_speed) != 2 or len(self.max_accel) != 2:
            raise ValueError("max_speed and max_accel must be [v, w] pairs")
        if min(self.max_speed) <= 0 or min(self.max_accel) <= 0:
            raise ValueError(f"max_speed and max_accel must be positive, got {self.max_speed}, "
                             f"{self.max_accel}")
        if not 0 <= self.max_reverse_speed <= self.max_speed[0]:
            raise ValueError(f"max_reverse_speed must lie in [0, max_speed[0]], got "
                             f"{self.max_reverse_speed}")
        if self.v_samples < 2 or self.w_samples < 2:
            raise ValueError(f"v_samples and w_samples must be >= 2, got {self.v_samples}, "
                             f"{self.w_samples}")
        w = self.weights
        if not isinstance(w, DWAWeights):
            raise ValueError(f"weights must be DWAWeights, got {type(w).__name__}")
        if min(w.goal, w.clearance, w.velocity, w.path) < 0 or not all(
            math.isfinite(x) for x in (w.goal, w.clearance, w.velocity, w.path)
        ):
            raise ValueError(f"weights must be finite and >= 0, got {w}")
        if not self.clearance_cap > 0 or not self.deviation_cap > 0:
            raise ValueError("clearance_cap and deviation_cap must be > 0")
        if not 0 <= self.safety_margin < self.clearance_cap:
            raise ValueError(f"safety_margin must lie in [0, clearance_cap), got {self.safety_margin}")
        if not self.ref_speed > 0 or not self.lookahead > 0 or not self.arrive_threshold > 0:
            raise ValueError("ref_speed, lookahead and arrive_threshold must be > 0")
        if self.arrive_progress_margin < 0:
            raise ValueError(f"arrive_progress_margin must be >= 0, got {self.arrive_progress_margin}")
        if self.rollout_model not in ("euler", "arc"):
            raise ValueError(f"rollout_model must be 'euler' or 'arc', got {self.rollout_model!r}")
        if self.max_input_points < 1 or self.max_points < 1:
            raise ValueError("max_input_points and max_points must be >= 1")
        if not self.path_interval > 0 or self.path_max_points < 2 or self.path_window < 1:
            raise ValueError("path_interval > 0, path_max_points >= 2 and path_window >= 1 needed")

    @property
    def speed_limit(self) -> float:
        """``v_cap = min(max_speed[0], ref_speed)``, the upper bound of ``v``."""
        return float(min(self.max_speed[0], self.ref_speed))

    @property
    def deviation_window(self) -> int:
        """Route samples searched ahead of the progress for a rollout end (covers its reach)."""
        reach = self.speed_limit * self.horizon * self.step_time + self.deviation_cap
        return max(self.path_window, int(math.ceil(reach / self.path_interval)) + 2)


class DWAGeometry(NamedTuple):
    """The robot polygon (a pytree: pass it to the jitted step like any array): counter-clockwise
    ``vertices`` and the half-spaces ``G q <= h`` of its edges (edge ``k`` from vertex ``k`` to
    ``k + 1``, :func:`mfneupan_jax.robot.polygon_halfspaces`)."""

    vertices: jax.Array  # (E, 2)
    G: jax.Array  # (E, 2) unit outward normals
    h: jax.Array  # (E,)


class DWAState(NamedTuple):
    """Carried between control steps (a pytree; batch it with ``vmap``).

    Attributes:
      path: the route.
      progress: ``()`` arc length reached along the route.
      last_action: ``(2,)`` the last executed ``[v, w]`` (the centre of the next window).
      step_count: ``()`` int32.
    """

    path: path_lib.RefPath
    progress: jax.Array
    last_action: jax.Array
    step_count: jax.Array


class DWAStats(NamedTuple):
    """Status of one step, as data."""

    best_score: jax.Array  # J of the chosen control (-inf when nothing was admissible)
    num_admissible: jax.Array  # int32, admissible candidates
    fallback: jax.Array  # bool, nothing admissible: the safest candidate was taken
    min_clearance: jax.Array  # exact clearance at the current pose (inf without points)
    chosen_clearance: jax.Array  # clearance c of the chosen rollout
    num_points: jax.Array  # int32 valid input points
    progress: jax.Array  # arc length along the route
    dist_to_end: jax.Array  # distance to the route end
    lateral: jax.Array  # distance to the route


class DWAOutput(NamedTuple):
    """Result of :func:`step` (a fresh pytree every call).

    Attributes:
      action: ``(2,)`` the command ``[v, w]``.
      arrived: ``()`` bool.
      state: the next :class:`DWAState`.
      trajectory: ``(T+1, 3)`` rollout of the chosen control.
      goal: ``(2,)`` the carrot.
      stats: :class:`DWAStats`.
    """

    action: jax.Array
    arrived: jax.Array
    state: DWAState
    trajectory: jax.Array
    goal: jax.Array
    stats: DWAStats


# --------------------------------------------------------------------------------------------
# Building blocks
# --------------------------------------------------------------------------------------------


def geometry(robot: Robot, dtype=jnp.float32) -> DWAGeometry:
    """The :class:`DWAGeometry` of a :class:`mfneupan_jax.robot.Robot`."""
    return DWAGeometry(vertices=jnp.asarray(robot.vertex_array, dtype),
                       G=jnp.asarray(robot.G, dtype), h=jnp.asarray(robot.h, dtype))


def make_path(cfg: DWAConfig, waypoints, curve_style: str = "line", min_radius: float = 4.0,
              start=None) -> path_lib.RefPath:
    """The route through ``waypoints`` ``(M, 3)``, sampled as ``cfg`` says (numpy, outside jit)."""
    return path_lib.make_path(waypoints, curve_style=curve_style, min_radius=min_radius,
                              interval=cfg.path_interval, max_points=cfg.path_max_points,
                              start=start)


def init_state(cfg: DWAConfig, path: path_lib.RefPath, velocity=None) -> DWAState:
    """A fresh state (progress 0; at rest unless ``velocity = [v, w]`` is given). Jittable."""
    dtype = path.points.dtype
    last = jnp.zeros((2,), dtype) if velocity is None else jnp.asarray(velocity, dtype)
    return DWAState(path=path, progress=jnp.zeros((), dtype), last_action=last,
                    step_count=jnp.zeros((), jnp.int32))


def dynamic_window(cfg: DWAConfig, last_action):
    """``(lo, hi)``, each ``(2,)`` ``[v, w]``: the window around ``last_action`` within the box."""
    dt = cfg.step_time
    box_lo = jnp.asarray([-cfg.max_reverse_speed, -cfg.max_speed[1]], last_action.dtype)
    box_hi = jnp.asarray([cfg.speed_limit, cfg.max_speed[1]], last_action.dtype)
    reach = jnp.asarray(cfg.max_accel, last_action.dtype) * dt
    lo = jnp.clip(last_action - reach, box_lo, box_hi)
    hi = jnp.clip(last_action + reach, box_lo, box_hi)
    return lo, hi


def _samples(lo, hi, n: int):
    """``n`` evenly spaced values in ``[lo, hi]``; the one nearest 0 is 0 when ``lo <= 0 <= hi``."""
    x = lo + (hi - lo) * jnp.linspace(0.0, 1.0, n, dtype=lo.dtype)
    near = jnp.argmin(jnp.abs(x))
    return jnp.where((jnp.arange(n) == near) & (lo <= 0) & (hi >= 0), jnp.zeros_like(x), x)


def control_grid(cfg: DWAConfig, lo, hi):
    """The ``(C, 2)`` candidates ``[v, w]`` of the window ``[lo, hi]`` (``v`` major)."""
    v = _samples(lo[0], hi[0], cfg.v_samples)
    w = _samples(lo[1], hi[1], cfg.w_samples)
    vv, ww = jnp.meshgrid(v, w, indexing="ij")
    return jnp.stack([vv.reshape(-1), ww.reshape(-1)], axis=-1)


def rollout_controls(cfg: DWAConfig, pose, controls):
    """Poses ``(C, T+1, 3)`` of constant ``controls: (C, 2)`` from ``pose: (3,)`` (module step 4)."""
    T, dt = cfg.horizon, cfg.step_time
    dtype = controls.dtype
    v, w = controls[:, 0:1], controls[:, 1:2]  # (C, 1)
    t = dt * jnp.arange(T + 1, dtype=dtype)[None, :]  # (1, T+1)
    th = pose[2] + w * t
    if cfg.rollout_model == "euler":
        th_k = th[:, :-1]  # heading at the start of each step
        zero = jnp.zeros_like(v)
        x = pose[0] + jnp.concatenate([zero, jnp.cumsum(dt * v * jnp.cos(th_k), axis=1)], axis=1)
        y = pose[1] + jnp.concatenate([zero, jnp.cumsum(dt * v * jnp.sin(th_k), axis=1)], axis=1)
    else:
        half = 0.5 * w * t
        chord = v * t * jnp.sinc(half / jnp.pi)  # jnp.sinc(x) = sin(pi x) / (pi x)
        x = pose[0] + chord * jnp.cos(pose[2] + half)
        y = pose[1] + chord * jnp.sin(pose[2] + half)
    return jnp.stack([x, y, th], axis=-1)


def polygon_distance(geom: DWAGeometry, qx, qy):
    """Exact signed distance of robot-frame points ``(qx, qy)`` (same shape) to the polygon.

    Outside: the Euclidean distance, the minimum over the edges of the point-to-segment distance
    (:func:`mfneupan_jax.robot.point_polygon_distance`); inside: ``max_k (G_k q - h_k) <= 0``
    (minus the depth), the values of :func:`mfneupan_jax.dune.polygon_clearance`. The loop over
    the ``E`` edges is unrolled: every operation is elementwise on the points' shape, which XLA
    fuses into one pass (the ``(..., E)`` intermediates of ``polygon_clearance`` cost 20x more
    here, where the clearance of every point at every pose of every candidate is needed).
    """
    V, G, h = geom.vertices.astype(qx.dtype), geom.G.astype(qx.dtype), geom.h.astype(qx.dtype)
    E = V.shape[0]
    d2 = depth = None
    for k in range(E):
        ax, ay = V[k, 0], V[k, 1]
        ex, ey = V[(k + 1) % E, 0] - ax, V[(k + 1) % E, 1] - ay
        px, py = qx - ax, qy - ay
        t = jnp.clip((px * ex + py * ey) / (ex * ex + ey * ey), 0.0, 1.0)
        dx, dy = px - t * ex, py - t * ey
        e = qx * G[k, 0] + qy * G[k, 1] - h[k]
        d2 = dx * dx + dy * dy if d2 is None else jnp.minimum(d2, dx * dx + dy * dy)
        depth = e if depth is None else jnp.maximum(depth, e)
    outside = depth > 0
    # the double where keeps the sqrt's derivative finite on the boundary
    return jnp.where(outside, jnp.sqrt(jnp.where(outside, d2, 1.0)), depth)


def rollout_clearance(geom: DWAGeometry, poses, points, valid):
    """Exact signed clearance ``(...,)`` of the robot at ``poses: (..., 3)`` to the valid
    ``points: (N, 2)`` (minimum over the points of :func:`polygon_distance`; ``+inf`` without
    valid points)."""
    c, s = jnp.cos(poses[..., 2:3]), jnp.sin(poses[..., 2:3])  # (..., 1)
    lead = (1,) * (poses.ndim - 1)
    rel_x = points[:, 0].reshape(lead + (-1,)) - poses[..., 0:1]  # (..., N)
    rel_y = points[:, 1].reshape(lead + (-1,)) - poses[..., 1:2]
    d = polygon_distance(geom, c * rel_x + s * rel_y, c * rel_y - s * rel_x)  # q = R^T (o - p)
    return jnp.min(jnp.where(valid.reshape(lead + (-1,)), d, jnp.inf), axis=-1)


def _nearest(valid, dist2, n_keep: int):
    """Indices ``(n_keep,)`` of the ``n_keep`` valid entries of smallest ``dist2`` and their mask."""
    _, idx = lax.top_k(-jnp.where(valid, dist2, jnp.inf), n_keep)
    return idx, valid[idx]


def _route_point(path: path_lib.RefPath, sigma):
    """Position ``(2,)`` on the route at arc length ``sigma`` (clamped to ``[0, L]``)."""
    return path_lib._interp(path, jnp.reshape(sigma, (1,)))[0, :2]


# --------------------------------------------------------------------------------------------
# The step
# --------------------------------------------------------------------------------------------


def step(cfg: DWAConfig, geom: DWAGeometry, state: DWAState, pose, points, mask) -> DWAOutput:
    """One DWA control step (module docstring). Jittable, ``vmap``-able over everything but
    ``cfg`` and ``geom``.

    Args:
      cfg: static config.
      geom: the robot polygon (:func:`geometry`).
      state: :class:`DWAState`.
      pose: ``(3,)`` world pose.
      points: ``(N, 2)`` world points; mask: ``(N,)`` bool, the real ones.
    """
    dtype = state.path.points.dtype
    pose = jnp.asarray(pose, dtype)
    points = jnp.asarray(points, dtype)
    valid = jnp.asarray(mask, bool) & jnp.all(jnp.isfinite(points), axis=-1)
    points = jnp.where(valid[:, None], points, 0.0)
    n_keep = min(cfg.max_points, points.shape[0])
    if n_keep < points.shape[0]:
        idx, valid_c = _nearest(valid, jnp.sum((points - pose[None, :2]) ** 2, axis=-1), n_keep)
        points_c = points[idx]
    else:
        points_c, valid_c = points, valid

    # route: progress, carrot, arrival
    path = state.path
    sigma, lateral = path_lib.project(path, pose[:2], state.progress, cfg.path_window)
    goal = _route_point(path, sigma + cfg.lookahead)
    end = path.points[path.num - 1, :2]
    dist_to_end = jnp.linalg.norm(end - pose[:2])
    arrived = path_lib.arrived(path, pose, sigma, cfg.arrive_threshold, cfg.arrive_progress_margin)

    # candidates and their rollouts
    lo, hi = dynamic_window(cfg, state.last_action.astype(dtype))
    U = control_grid(cfg, lo, hi)  # (C, 2)
    S = rollout_controls(cfg, pose, U)  # (C, T+1, 3)
    clear = jnp.min(rollout_clearance(geom, S[:, 1:], points_c, valid_c), axis=-1)  # (C,)
    a_v = float(cfg.max_accel[0])
    admissible = (clear >= cfg.safety_margin) & (
        jnp.abs(U[:, 0]) <= jnp.sqrt(2.0 * a_v * jnp.maximum(clear, 0.0))
    )

    # objective
    v_cap = cfg.speed_limit
    p_end = S[:, -1, :2]
    d0 = jnp.linalg.norm(goal - pose[:2])
    dT = jnp.linalg.norm(goal[None, :] - p_end, axis=-1)
    goal_term = jnp.clip((d0 - dT) / (v_cap * cfg.horizon * cfg.step_time), -1.0, 1.0)
    clear_term = jnp.clip(clear, 0.0, cfg.clearance_cap) / cfg.clearance_cap
    vel_term = U[:, 0] / v_cap
    _, dev = jax.vmap(lambda p: path_lib.project(path, p, sigma, cfg.deviation_window))(p_end)
    path_term = 1.0 - jnp.minimum(dev, cfg.deviation_cap) / cfg.deviation_cap
    w = cfg.weights
    score = (w.goal * goal_term + w.clearance * clear_term + w.velocity * vel_term
             + w.path * path_term)

    any_ok = jnp.any(admissible)
    best = jnp.argmax(jnp.where(admissible, score, -jnp.inf))
    safest = jnp.argmax(jnp.where(clear >= jnp.max(clear) - 1e-3, score, -jnp.inf))
    choice = jnp.where(any_ok, best, safest)
    action = jnp.where(arrived, jnp.clip(jnp.zeros((2,), dtype), lo, hi), U[choice])
    trajectory = rollout_controls(cfg, pose, action[None])[0]

    new_state = DWAState(path=path, progress=sigma, last_action=action,
                         step_count=state.step_count + 1)
    current = rollout_clearance(geom, pose[None], points_c, valid_c)[0]
    stats = DWAStats(
        best_score=jnp.where(any_ok, score[choice], -jnp.inf),
        num_admissible=jnp.sum(admissible.astype(jnp.int32)),
        fallback=~any_ok,
        min_clearance=current,
        chosen_clearance=clear[choice],
        num_points=jnp.sum(valid.astype(jnp.int32)),
        progress=sigma,
        dist_to_end=dist_to_end,
        lateral=lateral,
    )
    return DWAOutput(action=action, arrived=arrived, state=new_state, trajectory=trajectory,
                     goal=goal, stats=stats)


step_jit = jax.jit(step, static_argnums=(0,))
"""``jax.jit(step)`` with ``cfg`` static (one compile per config and input size)."""


# --------------------------------------------------------------------------------------------
# Convenience class for scripts and the IR-SIM controller
# --------------------------------------------------------------------------------------------


def _check_pose(pose) -> np.ndarray:
    p = np.asarray(pose, np.float64).reshape(-1)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ValueError(f"pose must be 3 finite values [x, y, theta], got {pose!r}")
    return p


class DWAPlanner:
    """Thin stateful wrapper around the jitted :func:`step` for scripts (numpy in).

    Inputs are validated here (clear ``ValueError``s), non-finite points are dropped and the
    points padded to ``cfg.max_input_points``, so the jitted step never recompiles when their
    number changes. Beyond ``max_input_points`` the points nearest the robot are kept (every
    dropped point is at least as far as every kept one; the count is in ``n_dropped_total``).
    """

    def __init__(self, cfg: DWAConfig = DWAConfig(), robot: Robot | None = None):
        self.cfg = cfg
        self.robot = robot if robot is not None else make_robot(length=1.6, width=2.0)
        self.geom = geometry(self.robot)
        self.path: path_lib.RefPath | None = None
        self.state: DWAState | None = None
        self.n_dropped_total = 0

    @classmethod
    def from_dict(cls, planner_cfg: Mapping[str, Any],
                  robot_cfg: Mapping[str, Any] | None = None) -> "DWAPlanner":
        """Builds a planner from plain mappings (resolved hydra groups), strict keys.

        Raises:
          ConfigError: unknown keys (in the planner, its ``weights`` or the robot mapping).
        """
        from mfneupan_jax.planner import _robot_from_dict  # noqa: PLC0415 - one robot parser

        cfg = from_dict(DWAConfig, dict(planner_cfg))
        robot = None if robot_cfg is None else _robot_from_dict(dict(robot_cfg))
        return cls(cfg, robot=robot)

    def set_path(self, waypoints, curve_style: str = "line", min_radius: float = 4.0, pose=None):
        """Sets the route through ``waypoints`` ``(M, 3)``; with ``pose`` the route starts there
        (prepended) and the planner is reset there."""
        start = None if pose is None else _check_pose(pose)
        self.path = make_path(self.cfg, waypoints, curve_style, min_radius, start=start)
        self.state = None
        if pose is not None:
            self.reset(pose)

    def reset(self, pose) -> None:
        """Restarts on the current route: progress 0, robot at rest (``pose`` is validated; the
        progress is found from it at the next step)."""
        if self.path is None:
            raise ValueError("set_path() must be called before reset()")
        _check_pose(pose)
        self.state = init_state(self.cfg, self.path)

    def padded_points(self, pose, points):
        """``(P (N, 2) float32, M (N,) bool)``: the finite ``points`` nearest ``pose`` padded to
        ``N = max_input_points`` (what :meth:`step` passes to the jitted step)."""
        pose = _check_pose(pose)
        if points is None:
            points = np.zeros((0, 2))
        pts = np.asarray(points, np.float64)
        if pts.size == 0:
            pts = pts.reshape(0, 2)
        if pts.ndim != 2 or pts.shape[1] != 2:
            raise ValueError(f"points must have shape (N, 2), got {pts.shape}")
        pts = pts[np.isfinite(pts).all(axis=1)]
        m = self.cfg.max_input_points
        if pts.shape[0] > m:
            d2 = np.sum((pts - pose[None, :2]) ** 2, axis=1)
            keep = np.sort(np.argpartition(d2, m - 1)[:m])
            self.n_dropped_total += pts.shape[0] - m
            logger.debug("kept the %d nearest of %d points (max_input_points)", m, pts.shape[0])
            pts = pts[keep]
        P = np.zeros((m, 2), np.float32)
        M = np.zeros((m,), bool)
        P[: pts.shape[0]], M[: pts.shape[0]] = pts, True
        return P, M

    def step(self, pose, points=None) -> DWAOutput:
        """One control step; returns the :class:`DWAOutput` (jax arrays) and keeps the state.

        Args:
          pose: ``(3,)`` world pose.
          points: ``(N, 2)`` world points (``None`` or empty: none); non-finite rows are dropped.

        Raises:
          ValueError: no path, a non-finite pose, points of a wrong shape.
        """
        if self.path is None:
            raise ValueError("set_path() must be called before step()")
        P, M = self.padded_points(pose, points)
        if self.state is None:
            self.reset(pose)
        out = step_jit(self.cfg, self.geom, self.state, np.asarray(pose, np.float32), P, M)
        self.state = out.state
        return out
