"""The planner: reference path + PAN (DUNE <-> NRMP alternation) + output policy, one jitted step.

Notation
--------
Frames: inputs and outputs are in the *world frame*; DUNE sees points in the *robot frame* at a
nominal pose, ``q = R(th)^T (o - p)``. Shapes: ``T`` horizon (``receding``), ``N`` padded input
points (``max_input_points``), ``N_d = dune_max_num`` points kept for DUNE, ``K = nrmp_max_num``
points per horizon step given to NRMP, ``E`` robot edges.

* ``pose: (3,)`` ``[x, y, th]``; ``points: (N, 2)`` with ``mask: (N,)``; optional
  ``velocities: (N, 2)`` (world, m/s), ``point_weights: (N,)``, ``step_index: (N,)`` int
  (``-1``: the point constrains every horizon step; ``j in 1..T``: only step ``j``; ``0``: only
  the current pose, i.e. the clearance/escape check of ``t = 0``, no NRMP step -- the current
  position of a moving obstacle whose future positions come as separate points).
* Nominal trajectory ``s_bar: (T+1, 3)``, ``u_bar: (T, 2)``; reference ``s_ref: (T+1, 3)``,
  ``v_ref: (T,)``.

One control step (:func:`step`)
-------------------------------
1. *Inputs*: non-finite points (or velocities, weights) are masked out and zeroed before any
   arithmetic. If more than ``N_d`` points are valid, the ``N_d`` nearest the robot are kept (in
   input order); every point dropped is at least as far as every point kept.
2. *Reference* (:mod:`mfneupan_jax.path`): progress along the route, ``s_ref``, ``v_ref`` (which
   ramps to 0 at the route end, negative when the end lies behind), shifted sideways where the
   route ahead is blocked (*Detour*), or with ``reroute_cells > 0`` replaced by a shortest grid
   path round the static points on the route ahead (:mod:`mfneupan_jax.reroute`).
3. *Warm start*: the previous NRMP controls shifted by one step (last one repeated) are the
   nominal controls; the nominal states are their rollout through the nonlinear unicycle from the
   current pose. The ADMM state is shifted the same way.
4. *PAN*, at most ``iter_num`` iterations (``lax.while_loop``; a masked fixed-length loop with
   ``pan_early_exit=False``, for reverse-mode gradients): move each point to ``o + t dt v`` for
   ``t = 0..T``, transform to the robot frame at ``s_bar_t`` and run DUNE on the whole
   ``(T+1, N_d, 2)`` batch (with ``dune_candidate_factor = c > 0``: rank the points per step by
   the exact polygon clearance, :func:`mfneupan_jax.dune.polygon_clearance`, ``O(E)`` a point,
   and run DUNE on the ``(T+1, c K, 2)`` batch of the nearest only; DUNE's estimate is within
   millimetres of the clearance, so the selection below is the same at a fraction of the network
   cost); for ``t = 1..T`` keep the ``K`` points of smallest estimated distance
   (``lax.top_k``; invalid points have distance ``+inf`` and are masked), with
   ``lambda = -R(th_bar_t) G^T mu``, ``mu^T h`` and the heading sensitivity
   ``lam_th = mu^T G (q_y, -q_x)`` (the derivative of ``mu^T (G R(th)^T (o - p) - h)`` in ``th``,
   used by NRMP when it supports it, so the obstacle rows are the first-order model of the
   estimate in the whole pose); solve NRMP; the new nominal is the rollout of
   the NRMP controls. If the nominal moved less than ``iter_threshold`` (max over ``k`` of
   ``||s_new_k - s_bar_k||``), the remaining iterations are skipped (under vmap: masked out)
   (:mod:`mfneupan_jax.pan`).
5. *Output policy*: ``v_out = a v_prev + (1 - a) v*`` (``a = v_filter``, 0 disables) clipped to
   ``[-max_reverse_speed, speed_limit]`` (``speed_limit = min(max_speed[0], ref_speed +
   ref_speed_margin)``, also NRMP's upper bound: the ``-eta d`` reward must not make the robot
   race past obstacles), ``w`` clipped to ``+-w_clip``, then the stop policy below. The executed action is ``u_prev`` of the next
   NRMP solve.

Policies (:mod:`mfneupan_jax.policies`, where each is described): the *stop / escape policy*
(in danger, the escape candidates, or the reference's stop rule with ``stop_policy="stop"``), the
*guard* (``guard_horizon > 0``: the plan checked one second ahead against the moving points, with
the *unseen margin* for space the sensor has not viewed), the *stall policy* (restarts, margin
relaxation and the stall break, for the reference's local minimum) and the *detour* (lateral
reference offsets where the route itself is blocked). :func:`step` is the pipeline
``_inputs -> _reference_stage -> _warm_start -> pan.solve -> _output_policy``.
"""

from __future__ import annotations

import logging
from typing import Any, Mapping, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from mfneupan_jax import nrmp as nrmp_lib
from mfneupan_jax import pan as pan_lib
from mfneupan_jax import path as path_lib
from mfneupan_jax import policies
from mfneupan_jax import reroute as reroute_lib
from mfneupan_jax.config import ConfigError, from_dict
from mfneupan_jax.dune import DuneParams, load_dune
from mfneupan_jax.planner_config import PlannerConfig
from mfneupan_jax.robot import Robot, make_robot, rollout

__all__ = [
    "PlannerConfig",
    "PlannerWeights",
    "PlannerParams",
    "PlannerState",
    "PlannerStats",
    "PlannerOutput",
    "make_path",
    "init_state",
    "step",
    "step_jit",
    "Planner",
]

logger = logging.getLogger(__name__)


PlannerWeights = nrmp_lib.NRMPWeights
"""The planner's differentiable weights are exactly NRMP's (one pytree, one set of defaults)."""


class PlannerParams(NamedTuple):
    """Everything differentiable: NRMP weights and the DUNE network (with the robot's G, h)."""

    weights: PlannerWeights
    dune: DuneParams


class PlannerState(NamedTuple):
    """Carried between control steps (a pytree; batch it with ``vmap``).

    Attributes:
      path: the route.
      progress: ``()`` arc length reached along the route.
      u_bar: ``(T, 2)`` last NRMP controls (shifted by one at the next step).
      s_bar: ``(T+1, 3)`` last optimal states (for display).
      warm: NRMP ADMM state of the last solve.
      last_action: ``(2,)`` the last executed ``[v, w]``.
      step_count: ``()`` int32 number of steps taken.
      stall: ``()`` int32 stall counter (steps): +1 while the progress rate is below
        ``stall_speed``, -1 otherwise (the stall policy, :mod:`mfneupan_jax.policies`).
      offset: ``()`` lateral offset (m, left positive) of the reference (detour).
      offset_hold: ``()`` progress (arc length) before which the offset is not dropped.
      seen_poses: ``(S, 3)`` sensor poses of the last ``S = guard_unseen_frames`` steps, newest
        first (row ``k`` is ``k`` steps old), kept while ``guard_unseen_speed > 0``;
        ``seen_valid: (S,)`` marks the filled rows.
      stuck, break_left: the stall break's counters (:func:`mfneupan_jax.policies.stall_break`).
      reroute_prev: ``(T+1, 2)`` the positions of the last grid re-route's reference, NaN where
        the last step followed the route (:mod:`mfneupan_jax.reroute`: the next re-route keeps
        to its side).
    """

    path: path_lib.RefPath
    progress: jax.Array
    u_bar: jax.Array
    s_bar: jax.Array
    warm: nrmp_lib.NRMPWarm
    last_action: jax.Array
    step_count: jax.Array
    stall: jax.Array
    offset: jax.Array
    offset_hold: jax.Array
    seen_poses: jax.Array
    seen_valid: jax.Array
    stuck: jax.Array
    break_left: jax.Array
    reroute_prev: jax.Array


class PlannerStats(NamedTuple):
    """Status of one step, as data."""

    nrmp: nrmp_lib.NRMPStats
    pan_iterations: jax.Array  # int32, PAN iterations whose result was kept
    pan_change: jax.Array  # nominal change of the last iteration run (m)
    num_points: jax.Array  # int32, valid input points
    num_dune_points: jax.Array  # int32, valid points after downsampling
    danger: jax.Array  # bool, clearance < collision_threshold
    stall: jax.Array  # int32 stall counter (steps) after this step
    restart: jax.Array  # bool, the warm start was discarded (stall restart)
    offset: jax.Array  # lateral offset of the reference (detour), m
    d_max: jax.Array  # safety margin d_max used by NRMP this step (relaxed while stalled)
    escape: jax.Array  # bool, the NRMP action was replaced by an escape / guard candidate
    stall_break: jax.Array  # bool, a stall break runs this step ("Stall policy")
    reroute: jax.Array  # bool, the reference follows the grid re-route (mfneupan_jax.reroute)
    progress: jax.Array  # arc length along the route
    remaining: jax.Array  # remaining arc length
    dist_to_end: jax.Array  # distance to the route end
    lateral: jax.Array  # distance to the path


class PlannerOutput(NamedTuple):
    """Result of :func:`step` (a fresh pytree every call).

    Attributes:
      action: ``(2,)`` the command ``[v, w]`` to execute.
      state: the next :class:`PlannerState`.
      opt_states: ``(T+1, 3)`` rollout of the optimal controls from the current pose.
      opt_controls: ``(T, 2)`` optimal controls.
      ref_states: ``(T+1, 3)``; ref_speeds: ``(T,)``.
      min_distance: ``()`` minimum DUNE clearance at the current pose (``inf`` without points).
      arrived: ``()`` bool; stopped: ``()`` bool, the command is a stop (arrival or no safe move).
      stats: :class:`PlannerStats`.
    """

    action: jax.Array
    state: PlannerState
    opt_states: jax.Array
    opt_controls: jax.Array
    ref_states: jax.Array
    ref_speeds: jax.Array
    min_distance: jax.Array
    arrived: jax.Array
    stopped: jax.Array
    stats: PlannerStats


# --------------------------------------------------------------------------------------------
# Path and state
# --------------------------------------------------------------------------------------------


def make_path(
    cfg: PlannerConfig, waypoints, curve_style: str = "line", min_radius: float = 4.0, start=None
) -> path_lib.RefPath:
    """The route through ``waypoints`` (``(M, 3)``), sampled as ``cfg`` says (numpy, outside jit)."""
    return path_lib.make_path(
        waypoints, curve_style=curve_style, min_radius=min_radius, interval=cfg.path_interval,
        max_points=cfg.path_max_points, start=start,
    )


def _reference(cfg: PlannerConfig, path, pose, progress):
    return path_lib.reference(
        path, pose, progress, horizon=cfg.receding, dt=cfg.step_time, ref_speed=cfg.ref_speed,
        window=cfg.path_window, ref_decel=cfg.ref_decel, approach_radius=cfg.approach_radius,
    )


def _zero_problem(cfg: PlannerConfig, dtype) -> nrmp_lib.NRMPProblem:
    T, K = cfg.receding, cfg.nrmp_max_num
    z = lambda *s: jnp.zeros(s, dtype)  # noqa: E731
    return nrmp_lib.NRMPProblem(
        s0=z(3), s_bar=z(T + 1, 3), u_bar=z(T, 2), s_ref=z(T + 1, 3), v_ref=z(T), u_prev=z(2),
        points=z(T, K, 2), lam=z(T, K, 2), mu_h=z(T, K), weights=z(T, K),
        mask=jnp.zeros((T, K), bool),
    )


def init_state(cfg: PlannerConfig, path: path_lib.RefPath, pose, velocity=None) -> PlannerState:
    """A fresh state at ``pose`` (jittable).

    The first nominal trajectory is the robot at rest at ``pose``: a nominal that drives ahead
    along the route could pass through an obstacle, and the DUNE features linearized there would
    push the plan out on the far side.

    Args:
      velocity: optional current ``[v, w]`` of the robot (default at rest).
    """
    pose = jnp.asarray(pose, path.points.dtype)
    dtype = pose.dtype
    T, dt = cfg.receding, cfg.step_time
    u_bar = jnp.zeros((T, 2), dtype)
    last = jnp.zeros((2,), dtype) if velocity is None else jnp.asarray(velocity, dtype)
    return PlannerState(
        path=path,
        progress=jnp.zeros((), dtype),
        u_bar=u_bar,
        s_bar=rollout(pose, u_bar, dt),
        warm=nrmp_lib.init_warm(cfg.nrmp_config, _zero_problem(cfg, dtype)),
        last_action=last,
        step_count=jnp.zeros((), jnp.int32),
        stall=jnp.zeros((), jnp.int32),
        offset=jnp.zeros((), dtype),
        offset_hold=jnp.zeros((), dtype),
        seen_poses=jnp.zeros((cfg.guard_unseen_frames, 3), dtype),
        seen_valid=jnp.zeros((cfg.guard_unseen_frames,), bool),
        stuck=jnp.zeros((), jnp.int32),
        break_left=jnp.zeros((), jnp.int32),
        reroute_prev=jnp.full((T + 1, 2), jnp.nan, dtype),
    )


def _shift_steps(x, T: int):
    """Shifts a ``(T * c,)`` per-step block by one step, repeating the last step."""
    c = x.shape[0] // T
    y = x.reshape(T, c)
    return jnp.concatenate([y[1:], y[-1:]], axis=0).reshape(-1)


def _shift_warm(cfg: PlannerConfig, warm: nrmp_lib.NRMPWarm) -> nrmp_lib.NRMPWarm:
    """Shifts the ADMM state by one horizon step.

    Layout (see :mod:`mfneupan_jax.nrmp`): ``x = [u (2T), d (T)]``; rows ``[u box (2T), rates (2T),
    d box (T), hinge (T K)]``, each ordered by horizon step.
    """
    T, K = cfg.receding, cfg.nrmp_max_num
    sizes = (2 * T, 2 * T, T, T * K)
    if warm.z.shape[0] != sum(sizes) or warm.x.shape[0] != 3 * T:
        return warm  # unknown layout: keep it unshifted

    def rows(v):
        parts, i = [], 0
        for n in sizes:
            parts.append(_shift_steps(v[i : i + n], T))
            i += n
        return jnp.concatenate(parts)

    x = jnp.concatenate([_shift_steps(warm.x[: 2 * T], T), _shift_steps(warm.x[2 * T :], T)])
    return nrmp_lib.NRMPWarm(x=x, z=rows(warm.z), y=rows(warm.y), rho_scale=warm.rho_scale)


# --------------------------------------------------------------------------------------------
# The step
# --------------------------------------------------------------------------------------------


def _downsample(valid, n_keep: int, dist2):
    """Indices ``(n_keep,)`` of the ``n_keep`` valid entries nearest the robot, in input order.

    ``dist2: (N,)`` squared distances to the robot. With at most ``n_keep`` valid entries all are
    kept; beyond, every dropped point is at least as far as every kept one (a near obstacle is
    never dropped for far clutter). The mask marks the valid ones among the indices.
    """
    n = valid.shape[0]
    d = jnp.where(valid, dist2, jnp.inf)
    _, near = lax.top_k(-d, n_keep)
    sel = jnp.zeros((n,), bool).at[near].set(True) & valid
    order = jnp.arange(n, dtype=jnp.int32)
    score = jnp.where(sel, -order, jnp.iinfo(jnp.int32).min).astype(jnp.float32)
    _, idx = lax.top_k(score, n_keep)
    return idx, sel[idx]


class _Inputs(NamedTuple):
    """The step's points after validation and downsampling to ``N_d``."""

    valid: jax.Array  # (N,) valid input points
    pts: jax.Array  # (N_d, 2) world points (zero where invalid)
    vel: jax.Array  # (N_d, 2) their velocities
    pw: jax.Array  # (N_d,) NRMP penalty weights
    sidx: jax.Array  # (N_d,) int32 step indices (-1: every step)
    d_valid: jax.Array  # (N_d,) valid among the kept
    nrmp: jax.Array  # (N_d,) constrain NRMP (False: the guard's look-ahead only)
    rr: jax.Array  # (N_d,) the grid re-route may count it as static


def _inputs(cfg: PlannerConfig, pose, points, mask, velocities, point_weights, step_index,
            dtype, nrmp_mask=None, reroute_mask=None) -> _Inputs:
    """Step 1: mask non-finite points, fill the optional inputs, keep the ``N_d`` nearest."""
    points = jnp.asarray(points, dtype)
    N = points.shape[0]
    valid = jnp.asarray(mask, bool) & jnp.all(jnp.isfinite(points), axis=-1)
    vel = jnp.zeros((N, 2), dtype) if velocities is None else jnp.asarray(velocities, dtype)
    pw = jnp.ones((N,), dtype) if point_weights is None else jnp.asarray(point_weights, dtype)
    sidx = (
        jnp.full((N,), -1, jnp.int32) if step_index is None else jnp.asarray(step_index, jnp.int32)
    )
    valid = valid & jnp.all(jnp.isfinite(vel), axis=-1) & jnp.isfinite(pw)
    points = jnp.where(valid[:, None], points, 0.0)
    vel = jnp.where(valid[:, None], vel, 0.0)
    pw = jnp.where(valid, pw, 0.0)
    n_d = min(cfg.dune_max_num, N)
    idx, d_valid = _downsample(valid, n_d, jnp.sum((points - pose[None, :2]) ** 2, axis=-1))
    nrmp = jnp.ones((N,), bool) if nrmp_mask is None else jnp.asarray(nrmp_mask, bool)
    rr = jnp.ones((N,), bool) if reroute_mask is None else jnp.asarray(reroute_mask, bool)
    return _Inputs(valid, points[idx], vel[idx], pw[idx], sidx[idx], d_valid, nrmp[idx], rr[idx])


def _reference_stage(cfg: PlannerConfig, dune: DuneParams, state: PlannerState, pose,
                     inp: _Inputs):
    """Step 2: the reference, the stall counter, the detour offset and the line-of-sight
    headings (:mod:`mfneupan_jax.policies`). Returns ``(ref, stall, offset, offset_hold)``."""
    ref = _reference(cfg, state.path, pose, state.progress)
    stall = policies.stall_update(cfg, state.stall, state.step_count, state.progress, ref)
    offset, offset_hold = policies.detour_offset(
        cfg, dune, ref, state.offset, state.offset_hold, inp.pts,
        inp.d_valid & inp.nrmp & (inp.sidx == -1),
        stall.long,
    )
    s_ref = policies.shift_reference(ref.s_ref, offset)
    rerouted, prev = jnp.zeros((), bool), state.reroute_prev
    if cfg.reroute_cells > 0:
        static = (inp.d_valid & inp.rr & (inp.sidx == -1)
                  & (jnp.sum(inp.vel ** 2, axis=-1) < cfg.reroute_speed ** 2))
        rr = reroute_lib.plan(cfg, dune.h, state.path, pose, ref, inp.pts, static, prev)
        s_ref, rerouted = jnp.where(rr.use, rr.s_ref, s_ref), rr.use
        prev = jnp.where(rr.use, rr.s_ref[:, :2], jnp.nan)
    turn = policies.los_turn(cfg, pose, s_ref, stall.long, ref.remaining)
    return (ref._replace(s_ref=s_ref.at[:, 2].add(turn)), stall, offset, offset_hold, rerouted,
            prev)


def _warm_start(cfg: PlannerConfig, state: PlannerState, pose, restart, dtype):
    """Step 3: the previous controls shifted by one step and their rollout, the shifted ADMM
    state; a stall restart discards both (the robot at rest, a fresh ADMM state)."""
    u_bar = jnp.concatenate([state.u_bar[1:], state.u_bar[-1:]], axis=0)
    u_bar = jnp.where(restart, jnp.zeros_like(u_bar), u_bar)
    s_bar = rollout(pose, u_bar, cfg.step_time)
    warm = jax.tree.map(
        lambda a, b: jnp.where(restart, b, a),
        _shift_warm(cfg, state.warm),
        nrmp_lib.init_warm(cfg.nrmp_config, _zero_problem(cfg, dtype)),
    )
    return s_bar, u_bar, warm


def _moved_points(cfg: PlannerConfig, inp: _Inputs, dtype):
    """The points at each horizon step, ``o + t dt v`` ``(T+1, N_d, 2)``, and which point
    constrains which step ``(T+1, N_d)`` (-1 every step, j only step j, 0 the current pose)."""
    t_idx = jnp.arange(cfg.receding + 1, dtype=jnp.int32)
    world = inp.pts[None] + (t_idx.astype(dtype) * cfg.step_time)[:, None, None] * inp.vel[None]
    sidx = inp.sidx[None, :]
    step_valid = inp.d_valid[None, :] & ((sidx == -1) | (sidx == t_idx[:, None]))
    return world, step_valid


def _heading_gain(cfg: PlannerConfig, stall, dtype):
    """The factor on NRMP's heading sensitivity this step: ``None`` (always on, or off) unless
    ``heading_sensitivity_stalled`` asks for it only while stalled (``stall_time`` or longer)."""
    if cfg.heading_sensitivity or not cfg.heading_sensitivity_stalled:
        return None
    return stall.long.astype(dtype)


def _relaxed_weights(cfg: PlannerConfig, weights: PlannerWeights, relax) -> PlannerWeights:
    """The stall policy's margin relaxation of ``d_max`` and ``q_s``."""
    d_max_full = weights.d_max
    d_max = d_max_full + relax * (jnp.minimum(cfg.stall_d_max, d_max_full) - d_max_full)
    q_s = weights.q_s * (1.0 + relax * (cfg.stall_q_gain - 1.0))
    return weights._replace(d_max=d_max, q_s=q_s)


def _reverse_bound(cfg: PlannerConfig, pose, ref):
    """The lower bound of ``v`` this step: ``-max_reverse_speed`` while the heading is within
    ``reverse_heading_limit`` of the reference heading (of the first horizon step) or the route
    end is within ``approach_radius`` (backing onto it over ground just crossed), else 0."""
    err = jnp.abs(jnp.mod(pose[2] - ref.s_ref[1, 2] + jnp.pi, 2 * jnp.pi) - jnp.pi)
    may = (err <= cfg.reverse_heading_limit) | (ref.remaining < cfg.approach_radius)
    return jnp.where(may, -cfg.max_reverse_speed, 0.0).astype(pose.dtype)


def _output_policy(cfg: PlannerConfig, dune: DuneParams, state: PlannerState, pose, inp: _Inputs,
                   ref, stall, pan: pan_lib.PanResult, world, step_valid, seen_poses, seen_valid,
                   v_lo):
    """Step 5: filter and clip NRMP's first control (``v >= v_lo``), then the guard or the escape
    / stop rule (:mod:`mfneupan_jax.policies`). Returns ``(policies.Action, policies.StallBreak,
    arrived)``."""
    dtype = pose.dtype
    u_star = pan.sol.u[0]
    a = cfg.v_filter
    # The solver meets its bounds to its tolerance; the command meets them exactly.
    v_out = jnp.clip(a * state.last_action[0] + (1.0 - a) * u_star[0], v_lo, cfg.speed_limit)
    w_out = jnp.clip(u_star[1], -cfg.w_clip, cfg.w_clip)
    action = jnp.stack([v_out, w_out]).astype(dtype)
    is_arrived = path_lib.arrived(
        state.path, pose, ref.progress, cfg.arrive_threshold, cfg.arrive_progress_margin
    )
    if cfg.guard_horizon > 0:
        brk = policies.stall_break(cfg, state, stall.stall, stall.cap, pose, inp.pts, inp.vel,
                                   inp.d_valid, is_arrived)
        calm = (policies.is_calm(cfg, pose, inp.pts, inp.vel, inp.d_valid)
                if cfg.guard_calm_reverse or cfg.guard_calm_reverse_speed is not None else None)
        act = policies.guard(cfg, dune, pose, action, pan.sol.u, pan.s_opt, pan.min_distance,
                             world, step_valid, ref.s_ref, seen_poses, seen_valid, brk.breaking,
                             is_arrived, v_lo, calm)
    else:
        brk = policies.StallBreak(state.stuck, state.break_left, jnp.zeros((), bool))
        act = policies.escape(cfg, dune, pose, action, pan.sol.u, pan.s_opt, pan.min_distance,
                              world, step_valid, is_arrived)
    return act._replace(action=jnp.where(is_arrived, jnp.zeros_like(act.action), act.action)), \
        brk, is_arrived


def step(
    params: PlannerParams,
    cfg: PlannerConfig,
    state: PlannerState,
    pose,
    points,
    mask,
    velocities=None,
    point_weights=None,
    step_index=None,
    nrmp_mask=None,
    reroute_mask=None,
) -> PlannerOutput:
    """One control step (pure; jit with ``cfg`` static). See the module docstring.

    Args:
      params: weights and DUNE.
      cfg: static configuration.
      state: from :func:`init_state` or the previous output.
      pose: ``(3,)`` current pose (world).
      points: ``(N, 2)`` world obstacle points; mask: ``(N,)`` bool, False = padding.
      velocities: optional ``(N, 2)`` point velocities (world, m/s).
      point_weights: optional ``(N,)`` multipliers of each point's NRMP penalty (default 1).
      step_index: optional ``(N,)`` int: ``-1`` every horizon step, ``j`` only step ``j``
        (``0``: the current pose only).
      nrmp_mask: optional ``(N,)`` bool; ``False``: the point constrains neither NRMP nor the
        detour, only the guard's look-ahead (and so the stall break's): what the robot remembers
        behind it among movers, or movers that left the view (``MultiFrameConfig.memory_guard``,
        ``coast_guard``). Default: every point does.
      reroute_mask: optional ``(N,)`` bool; ``False``: the grid re-route never counts the point
        as static (``reroute_cells > 0``; ``MultiFrameConfig.reroute_tentative``). Default: every
        slow point that constrains every horizon step may.
    """
    dune = params.dune
    dtype = state.path.points.dtype
    pose = jnp.asarray(pose, dtype)
    seen_poses, seen_valid = policies.remember_sensor_pose(cfg, pose, state.seen_poses,
                                                           state.seen_valid)
    inp = _inputs(cfg, pose, points, mask, velocities, point_weights, step_index, dtype, nrmp_mask,
                  reroute_mask)
    ref, stall, offset, offset_hold, rerouted, reroute_prev = _reference_stage(cfg, dune, state,
                                                                             pose, inp)
    s_bar, u_bar, warm = _warm_start(cfg, state, pose, stall.restart, dtype)
    world, step_valid = _moved_points(cfg, inp, dtype)
    nrmp_valid = step_valid & inp.nrmp[None, :]
    weights = _relaxed_weights(cfg, params.weights, stall.relax)
    v_lo = _reverse_bound(cfg, pose, ref)
    pan = pan_lib.solve(cfg, weights, dune, pose, state.last_action, ref, world, nrmp_valid,
                        inp.pw, s_bar, u_bar, warm,
                        v_min=None if cfg.reverse_heading_limit >= np.pi else v_lo,
                        heading_gain=_heading_gain(cfg, stall, dtype))
    act, brk, is_arrived = _output_policy(cfg, dune, state, pose, inp, ref, stall, pan, world,
                                          step_valid, seen_poses, seen_valid, v_lo)

    new_state = PlannerState(
        path=state.path, progress=ref.progress, u_bar=act.u_next, s_bar=act.s_next,
        warm=pan.sol.warm, last_action=act.action, step_count=state.step_count + 1,
        stall=stall.stall, offset=offset, offset_hold=offset_hold, seen_poses=seen_poses,
        seen_valid=seen_valid, stuck=brk.stuck, break_left=brk.break_left,
        reroute_prev=reroute_prev,
    )
    stats = PlannerStats(
        nrmp=pan.sol.stats, pan_iterations=pan.used, pan_change=pan.change,
        num_points=jnp.sum(inp.valid.astype(jnp.int32)),
        num_dune_points=jnp.sum(inp.d_valid.astype(jnp.int32)), danger=act.danger,
        stall=stall.stall, restart=stall.restart, offset=offset,
        d_max=jnp.asarray(weights.d_max, dtype), escape=act.escaped, stall_break=brk.breaking,
        reroute=rerouted,
        progress=ref.progress, remaining=ref.remaining, dist_to_end=ref.dist_to_end,
        lateral=ref.lateral,
    )
    return PlannerOutput(
        action=act.action, state=new_state, opt_states=pan.s_opt, opt_controls=pan.sol.u,
        ref_states=ref.s_ref, ref_speeds=ref.v_ref, min_distance=pan.min_distance,
        arrived=is_arrived, stopped=is_arrived | act.stop, stats=stats,
    )


step_jit = jax.jit(step, static_argnums=(1,))
"""``jax.jit(step)`` with ``cfg`` static (one compile per config and input size)."""


def _step_flat(leaves, treedef, cfg, *args):
    return step(jax.tree.unflatten(treedef, leaves), cfg, *args)


# The convenience classes pass the parameters as a flat list of arrays: flattening the DUNE
# weights' nnx.State (and putting Python-float weights on the device) on every call costs more
# than the rest of the argument handling.
_step_flat_jit = jax.jit(_step_flat, static_argnums=(1, 2))


def flatten_params(params: PlannerParams):
    """``(leaves, treedef)`` of ``params`` with every leaf a jax array (see ``_step_flat_jit``)."""
    leaves, treedef = jax.tree.flatten(params)
    return [jnp.asarray(x) for x in leaves], treedef


# --------------------------------------------------------------------------------------------
# Convenience class for scripts
# --------------------------------------------------------------------------------------------

_ROBOT_KEYS = ("vertices", "length", "width")


def _robot_from_dict(robot_cfg: Mapping[str, Any]) -> Robot:
    unknown = sorted(set(robot_cfg) - set(_ROBOT_KEYS))
    if unknown:
        raise ConfigError(f"robot: unknown key(s) {unknown}; valid keys are {list(_ROBOT_KEYS)}")
    for k in _ROBOT_KEYS:
        v = robot_cfg.get(k)
        flat = np.ravel(np.asarray(v, dtype=object)) if v is not None else []
        if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in flat):
            raise ConfigError(f"robot.{k}: expected numbers, got {v!r}")
    return make_robot(**{k: robot_cfg.get(k) for k in _ROBOT_KEYS})


def _same_polygon(robot: Robot, G, h) -> bool:
    G, h = np.asarray(G, np.float64), np.asarray(h, np.float64)
    return G.shape == robot.G.shape and np.allclose(G, robot.G, atol=1e-4) and np.allclose(
        h, robot.h, atol=1e-4
    )


class Planner:
    """Thin stateful wrapper around the jitted :func:`step` for scripts (numpy in).

    Inputs are validated here (clear ``ValueError``s), non-finite points are dropped, and the
    points are padded to ``cfg.max_input_points`` so the jitted step never recompiles when their
    number changes. Beyond ``max_input_points`` the points nearest the robot are kept (every
    dropped point is at least as far as every kept one; the count is in ``n_dropped_total``).
    """

    def __init__(
        self,
        cfg: PlannerConfig = PlannerConfig(),
        robot: Robot | None = None,
        weights: PlannerWeights | None = None,
        dune: DuneParams | None = None,
        checkpoint=None,
    ):
        self.cfg = cfg
        meta: dict = {}
        if dune is None:
            dune, meta = load_dune(checkpoint)
        if robot is None:
            robot = make_robot(length=1.6, width=2.0)
            if "robot" in meta:
                ckpt_robot = make_robot(vertices=meta["robot"]["vertices"])
                if not _same_polygon(robot, ckpt_robot.G, ckpt_robot.h):
                    robot = ckpt_robot
        if not _same_polygon(robot, dune.G, dune.h):
            raise ValueError(
                f"the DUNE model was trained for another robot polygon than {robot.vertices}; "
                "train a checkpoint for this robot with `python train/train_dune.py robot=...`"
            )
        self.robot = robot
        self.params = PlannerParams(weights=weights or PlannerWeights(), dune=dune)
        self.path: path_lib.RefPath | None = None
        self.state: PlannerState | None = None
        self.n_dropped_total = 0  # input points beyond max_input_points (farthest dropped)

    @property
    def params(self) -> PlannerParams:
        """Weights and DUNE (assignable; the flat copy the jitted step takes is kept in sync)."""
        return self._params

    @params.setter
    def params(self, value: PlannerParams) -> None:
        self._params = value
        self.flat_params = flatten_params(value)

    @classmethod
    def from_dict(
        cls, planner_cfg: Mapping[str, Any], robot_cfg: Mapping[str, Any] | None = None,
        checkpoint=None,
    ) -> "Planner":
        """Builds a planner from plain mappings (e.g. resolved hydra groups), strict keys.

        ``planner_cfg`` holds :class:`PlannerConfig` keys plus optional ``weights``
        (:class:`PlannerWeights` keys) and ``checkpoint`` (a DUNE checkpoint directory, ``None`` =
        the shipped default; the ``checkpoint`` argument overrides it).
        """
        d = dict(planner_cfg)
        w = dict(d.pop("weights", None) or {})
        ckpt = d.pop("checkpoint", None)
        if checkpoint is not None:
            ckpt = checkpoint
        cfg = from_dict(PlannerConfig, d)
        unknown = sorted(set(w) - set(PlannerWeights._fields))
        if unknown:
            raise ConfigError(
                f"weights: unknown key(s) {unknown}; valid keys are {list(PlannerWeights._fields)}"
            )
        weights = PlannerWeights(**{k: _as_weight(v) for k, v in w.items()})
        robot = None if robot_cfg is None else _robot_from_dict(robot_cfg)
        return cls(cfg, robot=robot, weights=weights, checkpoint=ckpt)

    def set_path(self, waypoints, curve_style: str = "line", min_radius: float = 4.0, pose=None):
        """Sets the route through ``waypoints`` ``(M, 3)``.

        With ``pose``, the route starts at ``pose`` (prepended) and the planner is reset there;
        otherwise the state is created at the first :meth:`step` (or by :meth:`reset`).
        """
        start = None if pose is None else _check_pose(pose)
        self.path = make_path(self.cfg, waypoints, curve_style, min_radius, start=start)
        self.state = None
        if pose is not None:
            self.reset(pose)

    def reset(self, pose) -> None:
        """Restarts at ``pose`` on the current route (progress 0, robot at rest)."""
        if self.path is None:
            raise ValueError("set_path() must be called before reset()")
        self.state = init_state(self.cfg, self.path, jnp.asarray(_check_pose(pose), jnp.float32))

    def _defaults(self):
        """Cached padded default velocities (0), weights (1) and step indices (-1).

        numpy like the arrays passed when given, so both hit the same jit cache entry.
        """
        m = self.cfg.max_input_points
        if getattr(self, "_default_inputs", None) is None or self._default_inputs[0].shape[0] != m:
            arrays = (np.zeros((m, 2), np.float32), np.ones((m,), np.float32),
                      np.full((m,), -1, np.int32))
            for a in arrays:
                a.flags.writeable = False
            self._default_inputs = arrays
        return self._default_inputs

    def step(self, pose, points=None, velocities=None, point_weights=None, step_index=None):
        """One control step; returns the :class:`PlannerOutput` (jax arrays) and keeps the state.

        Args:
          pose: ``(3,)`` world pose.
          points: ``(N, 2)`` world points (``None`` or empty: none); non-finite rows are dropped.
          velocities: optional ``(N, 2)``; point_weights: optional ``(N,)``; step_index:
            optional ``(N,)`` ints in ``{-1, 0..T}`` (``0``: the current pose only).

        Raises:
          ValueError: no path, non-finite pose, wrong shapes, bad step indices.
        """
        if self.path is None:
            raise ValueError("set_path() must be called before step()")
        pose = _check_pose(pose)
        cfg = self.cfg
        if points is None:
            points = np.zeros((0, 2))
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2:
            if pts.size == 0:
                pts = pts.reshape(0, 2)
            else:
                raise ValueError(f"points must have shape (N, 2), got {pts.shape}")
        n = pts.shape[0]
        m = cfg.max_input_points
        keep = np.isfinite(pts).all(axis=1)
        # Optional inputs left out pass cached defaults (no per-step validation or transfer).
        vel = pw = sidx = None
        if velocities is not None:
            vel = _optional(velocities, (n, 2), "velocities", np.float64, 0.0)
            keep &= np.isfinite(vel).all(axis=1)
        if point_weights is not None:
            pw = _optional(point_weights, (n,), "point_weights", np.float64, 1.0)
            if np.any(pw[np.isfinite(pw)] < 0):
                raise ValueError("point_weights must be >= 0")
            keep &= np.isfinite(pw)
        if step_index is not None:
            sidx = _optional(step_index, (n,), "step_index", None, -1)
            if sidx.size and not np.all(np.equal(np.mod(sidx, 1), 0)):
                raise ValueError("step_index must hold integers")
            sidx = sidx.astype(np.int64)
            if np.any((sidx < -1) | (sidx > cfg.receding)):
                raise ValueError(f"step_index values must be -1 or in 0..{cfg.receding}")
        rows = None if keep.all() else np.flatnonzero(keep)
        if (n if rows is None else rows.size) > m:
            base = np.arange(n) if rows is None else rows
            d2 = np.sum((pts[base] - pose[None, :2]) ** 2, axis=1)
            rows = np.sort(base[np.argpartition(d2, m - 1)[:m]])
            self.n_dropped_total += base.size - m
            logger.debug("kept the %d nearest of %d points (max_input_points)", m, base.size)
        take = (lambda a: a) if rows is None else (lambda a: a[rows])  # noqa: E731
        pts = take(pts)
        k = pts.shape[0]
        P = np.zeros((m, 2), np.float32)
        M = np.zeros((m,), bool)
        P[:k], M[:k] = pts, True
        V, W, S = self._defaults()
        if vel is not None:
            V = np.zeros((m, 2), np.float32)
            V[:k] = take(vel)
        if pw is not None:
            W = np.ones((m,), np.float32)
            W[:k] = take(pw)
        if sidx is not None:
            S = np.full((m,), -1, np.int32)
            S[:k] = take(sidx)
        if self.state is None:
            self.reset(pose)
        out = _step_flat_jit(
            *self.flat_params, cfg, self.state, np.asarray(pose, np.float32), P, M, V, W, S
        )
        self.state = out.state
        return out


def _as_weight(v):
    if isinstance(v, (list, tuple)):
        return tuple(float(x) for x in v)
    return float(v)


def _check_pose(pose) -> np.ndarray:
    p = np.asarray(pose, dtype=np.float64).reshape(-1) if np.size(pose) == 3 else None
    if p is None:
        raise ValueError(f"pose must be [x, y, theta] (3 values), got shape {np.shape(pose)}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"pose contains NaN or inf: {p}")
    return p


def _optional(x, shape, name, dtype, fill):
    if x is None:
        return np.full(shape, fill, dtype=dtype or np.int64)
    a = np.asarray(x, dtype=dtype) if dtype is not None else np.asarray(x)
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
    if dtype is None and a.size and not np.issubdtype(a.dtype, np.number):
        raise ValueError(f"{name} must be numeric")
    return a
