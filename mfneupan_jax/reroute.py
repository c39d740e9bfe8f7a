"""Grid re-route: a local shortest path round static obstacles on the route (optional).

NRMP is a local method: a block wider than the robot straight on the route is a local minimum
in front of which the robot parks, and the stall policy's lateral detour (a shift of the whole
horizon) cannot go round a block larger than its offset. With ``reroute_cells = n > 0`` every
step checks whether the route within ``reroute_lookahead`` m ahead of the robot's projection
passes closer than ``r = max(h) + reroute_clearance`` (``h``: the robot polygon's edge
distances, so ``max(h)`` is half its larger side) to a *static* point: a valid point that
constrains every horizon step (not a time-indexed virtual point) and moves slower than
``reroute_speed`` (movers are NRMP's and the guard's; a mover's points reported at zero velocity,
before its track is confirmed, count as static unless ``MultiFrameConfig.reroute_tentative`` is
off; the planner's ``reroute_mask`` input).
If it does, a shortest 8-connected path is planned on an ``n x n`` grid of ``reroute_cell`` m
cells centred on the robot, from the robot's cell to the farthest route sample within the
lookahead that is inside the grid and free, and the horizon's reference states follow that
path at the route's reference speed instead of the route. Progress, the stall counter and
arrival stay measured on the route.

Cell costs (per metre): ``1`` in the open, rising linearly to ``1 + reroute_margin_cost`` from
``r + reroute_margin`` down to ``r`` from the nearest static point, and :data:`BLOCKED` inside
``r``; the cost of a move is that of the cell entered, so the robot's own cell (a robot parked
close to an obstacle) costs nothing. A path through a blocked cell is no path: the route is kept.
Unseen cells are free. Cells along the last step's re-route cost ``reroute_keep`` times as much,
so that the path keeps to the side it chose (two near-equal ways round a block would otherwise
take turns from step to step, and the robot would follow neither). The distance field is a
fixed number (``2 n``) of Bellman-Ford sweeps over the grid (:func:`distance_field`, tested
against Dijkstra), the path its steepest descent from the robot's cell, smoothed by a moving
average. All of it runs only on steps whose route is
blocked with a free sample beyond (``lax.cond``; under ``vmap`` every step pays for it): a
re-routing step costs about twice a plain one on a 2-core CPU.

Shapes: ``N`` points, ``n`` cells a side, ``T + 1`` reference states.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp

from . import path as path_lib

if TYPE_CHECKING:  # pragma: no cover
    from .planner_config import PlannerConfig

__all__ = ["BLOCKED", "Reroute", "cell_costs", "distance_field", "descend", "plan"]

BLOCKED = 1000.0  # per-metre cost of a cell within the inflation radius of a static point
_NEIGHBOURS = tuple((di, dj) for di in (-1, 0, 1) for dj in (-1, 0, 1) if (di, dj) != (0, 0))
_ROUTE_SAMPLES = 32  # route samples the blocked check and the target choice look at


class Reroute(NamedTuple):
    """One step's re-route."""

    use: jax.Array  # bool: the reference follows the grid path
    s_ref: jax.Array  # (T+1, 3) reference states along the grid path
    blocked: jax.Array  # bool: the route ahead is blocked by a static point
    cost: jax.Array  # path cost (m-equivalent) from the robot's cell to the target


def _nearest_distance(q, pts, valid):
    """Distance from each ``q: (M, 2)`` to the nearest valid point (inf without one) -> ``(M,)``."""
    d2 = jnp.sum((q[:, None, :] - pts[None, :, :]) ** 2, axis=-1)
    return jnp.sqrt(jnp.min(jnp.where(valid[None, :], d2, jnp.inf), axis=-1))


def cell_costs(dist, radius: float, margin: float, margin_cost: float):
    """Per-metre cost of cells whose nearest static point is ``dist`` away (any shape)."""
    ramp = 1.0 + margin_cost * jnp.clip((radius + margin - dist) / max(margin, 1e-9), 0.0, 1.0)
    return jnp.where(dist < radius, BLOCKED, ramp)


def distance_field(cost, target, cell: float, sweeps: int):
    """Cost-to-go from every cell to ``target`` (a flat cell index) over an 8-connected grid
    whose moves cost their length (``cell``, ``sqrt(2) cell``) times the ``cost: (n, n)`` of the
    cell entered: ``sweeps`` Bellman-Ford sweeps (exact once ``sweeps`` exceeds the number of
    moves of every shortest path) -> ``(n, n)``."""
    n0, n1 = cost.shape
    D = jnp.full((n0 * n1,), jnp.inf, cost.dtype).at[target].set(0.0).reshape(n0, n1)
    inf = jnp.asarray(jnp.inf, cost.dtype)

    Cp = jnp.pad(cost, 1, constant_values=inf)
    # moving from a cell to its neighbour (di, dj) enters that neighbour: its cost
    step = [(di, dj, math.hypot(di, dj) * cell * Cp[1 + di:1 + di + n0, 1 + dj:1 + dj + n1])
            for di, dj in _NEIGHBOURS]

    def sweep(_, D):
        P = jnp.pad(D, 1, constant_values=inf)
        best = D
        for di, dj, c in step:
            best = jnp.minimum(best, P[1 + di:1 + di + n0, 1 + dj:1 + dj + n1] + c)
        return best

    return jax.lax.fori_loop(0, sweeps, sweep, D)


def descend(D, cost, start, cell: float, steps: int):
    """Steepest descent of the distance field ``D: (n, n)`` from the cell ``start = (i, j)``:
    ``steps`` moves, each to the neighbour minimising move cost + cost-to-go (staying put at the
    target, or where the field has not reached) -> ``(steps + 1, 2)`` int32 cells."""
    n0, n1 = D.shape
    inf = jnp.asarray(jnp.inf, D.dtype)
    Dp = jnp.pad(D, 1, constant_values=inf)
    Cp = jnp.pad(cost, 1, constant_values=inf)
    moves = jnp.asarray(_NEIGHBOURS, jnp.int32)
    lengths = jnp.asarray([math.hypot(di, dj) for di, dj in _NEIGHBOURS], D.dtype) * cell

    def move(ij, _):
        nb = ij[None, :] + moves + 1  # padded indices
        togo = Dp[nb[:, 0], nb[:, 1]]
        k = jnp.argmin(togo + lengths * Cp[nb[:, 0], nb[:, 1]])
        better = togo[k] < D[ij[0], ij[1]]
        nxt = jnp.where(better, ij + moves[k], ij)
        nxt = jnp.clip(nxt, 0, jnp.asarray([n0 - 1, n1 - 1]))
        return nxt, nxt

    start = jnp.asarray(start, jnp.int32)
    _, cells = jax.lax.scan(move, start, None, length=steps)
    return jnp.concatenate([start[None], cells], axis=0)


def _resample(poly, spacing, count: int, fallback_heading):
    """``count`` states ``[x, y, th]`` at arc lengths ``k spacing`` along the polyline ``poly:
    (W, 2)`` (clamped to its end); headings of the segments there (``fallback_heading`` where the
    polyline has no length)."""
    seg = poly[1:] - poly[:-1]
    seg_len = jnp.linalg.norm(seg, axis=-1)
    arc = jnp.concatenate([jnp.zeros((1,), poly.dtype), jnp.cumsum(seg_len)])
    total = arc[-1]
    s = jnp.minimum(jnp.arange(count, dtype=poly.dtype) * spacing, total)
    i = jnp.clip(jnp.searchsorted(arc, s, side="right") - 1, 0, seg.shape[0] - 1)
    frac = jnp.clip((s - arc[i]) / jnp.maximum(seg_len[i], 1e-9), 0.0, 1.0)
    xy = poly[i] + frac[:, None] * seg[i]
    # the heading of the segment there, or of the last segment with length before it
    has_len = seg_len > 1e-6
    last_idx = jax.lax.cummax(jnp.where(has_len, jnp.arange(seg.shape[0]), -1))
    j = last_idx[i]
    th_seg = jnp.arctan2(seg[:, 1], seg[:, 0])
    th = jnp.where(j >= 0, th_seg[jnp.maximum(j, 0)], fallback_heading)
    return xy, th


def plan(cfg: "PlannerConfig", robot_h, path: path_lib.RefPath, pose, ref, pts, static,
         prev=None) -> Reroute:
    """The step's re-route (see the module docstring); ``ref`` is the route's
    :class:`~mfneupan_jax.path.Reference`, ``pts: (N, 2)`` world points, ``static: (N,)`` the
    valid, slow ones, ``robot_h`` the robot polygon's edge distances, ``prev: (T+1, 2)`` the
    last re-route's reference positions (NaN: none), whose cells cost ``reroute_keep`` times as
    much: the path keeps to the side it chose."""
    # The grid path is a discrete choice: no gradient flows through it (the tuner differentiates
    # the planner in its weights; a path's zero-length segments would give NaN).
    pose, ref, pts, prev = jax.lax.stop_gradient((pose, ref, pts, prev))
    n, cell = cfg.reroute_cells, cfg.reroute_cell
    dtype = pose.dtype
    radius = jnp.max(robot_h) + cfg.reroute_clearance
    T = cfg.receding

    # 1. Is the route ahead blocked, and where does it come free again?
    arcs = ref.progress + jnp.linspace(0.0, cfg.reroute_lookahead, _ROUTE_SAMPLES, dtype=dtype)
    samples = path_lib._interp(path, arcs)[:, :2]
    d_route = _nearest_distance(samples, pts, static)
    blocked = jnp.any(d_route < radius) & (ref.remaining > cfg.approach_radius)
    half = 0.5 * n * cell
    origin = pose[:2] - half  # corner of the grid (cell (0, 0) spans origin .. origin + cell)
    inside = jnp.all(jnp.abs(samples - pose[None, :2]) < half - cell, axis=-1)
    free = inside & (d_route >= radius) & (arcs <= path.length)
    # the farthest free sample; at least one blocked sample before it
    first_blocked = jnp.argmax(d_route < radius)
    cand = free & (jnp.arange(_ROUTE_SAMPLES) > first_blocked)
    k = _ROUTE_SAMPLES - 1 - jnp.argmax(cand[::-1])
    has_target = jnp.any(cand)
    tgt_ij = jnp.clip(jnp.floor((samples[k] - origin) / cell).astype(jnp.int32), 0, n - 1)

    # 2. The grid, its distance field to the target and the path from the robot's cell.
    def grid_path(_):
        ij = jnp.stack(jnp.meshgrid(jnp.arange(n), jnp.arange(n), indexing="ij"), axis=-1)
        centres = origin[None, :] + cell * (ij.reshape(-1, 2).astype(dtype) + 0.5)
        cost = cell_costs(_nearest_distance(centres, pts, static), radius, cfg.reroute_margin,
                          cfg.reroute_margin_cost)
        if prev is not None:
            near_prev = _nearest_distance(centres, jnp.nan_to_num(prev),
                                          jnp.all(jnp.isfinite(prev), -1))
            cost = jnp.where((near_prev <= 1.5 * cell) & (cost < BLOCKED), cfg.reroute_keep * cost,
                             cost)
        cost = cost.reshape(n, n)
        D = distance_field(cost, tgt_ij[0] * n + tgt_ij[1], cell, 2 * n)
        start = jnp.full((2,), n // 2, jnp.int32)  # the robot sits at the grid's centre
        steps = int(math.ceil(T * cfg.step_time * cfg.ref_speed / cell)) + 2
        cells = descend(D, cost, start, cell, steps)
        poly = origin[None, :] + cell * (cells.astype(dtype) + 0.5)
        # a moving average over three cells straightens the 45-degree steps; the robot starts it
        smooth = jnp.concatenate([poly[:1], poly, poly[-1:]], axis=0)
        poly = (smooth[:-2] + smooth[1:-1] + smooth[2:]) / 3.0
        poly = jnp.concatenate([pose[None, :2], poly[1:]], axis=0)
        xy, th = _resample(poly, cfg.ref_speed * cfg.step_time, T + 1, ref.s_ref[0, 2])
        th = th + 2 * jnp.pi * jnp.round((pose[2] - th) / (2 * jnp.pi))  # within pi of the heading
        s_ref = jnp.concatenate([xy, th[:, None]], axis=1).astype(dtype)
        return s_ref, D[start[0], start[1]]

    def no_path(_):
        return ref.s_ref.astype(dtype), jnp.asarray(jnp.inf, dtype)

    # Without a target the grid is not needed (a real branch unbatched; under vmap both run).
    s_ref, cost_to_go = jax.lax.cond(blocked & has_target, grid_path, no_path, None)
    use = blocked & has_target & (cost_to_go < 0.5 * BLOCKED * cell)
    return Reroute(use=use, s_ref=s_ref, blocked=blocked, cost=cost_to_go)
