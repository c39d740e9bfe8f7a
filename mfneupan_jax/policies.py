"""The planner's safety and progress policies: stop / escape, guard, stall, detour, unseen space.

Each is a pure function of the planner's static config (:class:`mfneupan_jax.planner.PlannerConfig`)
and arrays; :func:`mfneupan_jax.planner.step` composes them around PAN. Shapes as in
:mod:`mfneupan_jax.planner`: ``T`` horizon, ``N_d`` points kept for DUNE, ``C`` candidates,
``K = guard_horizon``; ``world: (T+1, N_d, 2)`` the points moved by ``t dt v`` and
``step_valid: (T+1, N_d)`` which point constrains which step.

Stop / escape policy (replaces the reference's "output zero below 0.1 m", which freezes the
robot in front of movers and deadlocks in static worlds):

* Arrived (within ``arrive_threshold`` of the route end): command ``[0, 0]``, ``stopped = True``.
* Danger (the DUNE clearance at the current pose, or the one predicted after executing the
  action for one step with the points moved by ``dt v``, is below ``collision_threshold``): the
  robot keeps planning. The action with ``|v|`` capped to ``escape_speed`` is executed if its
  predicted clearance is at least ``min(current clearance, collision_threshold)``; otherwise the
  candidate among ``{(+-escape_speed, 0), (0, +-w_clip), (0, 0)}`` with the largest predicted
  clearance is executed. ``stopped`` is True only when that choice is ``(0, 0)``, and the next step
  plans again from scratch: there is no latched freeze. (The one-step check matters because the
  NRMP obstacle rows depend on the position only: turning in place can swing a corner of the
  rectangle into an obstacle.)
* Guard (``guard_horizon = K > 0``; off by default, on in ``planner=mfneupan``): the one-step
  check above cannot see a mover that will arrive within the next second, nor can NRMP, linearized
  about a robot at rest, express "turn, then drive away"; among movers faster than
  ``max_reverse_speed`` a stalled robot was run over. With the guard, the executed plan (the
  action, then the NRMP controls) is rolled out over ``K`` steps and scored by
  ``min_t (clearance_t + guard_slack t dt)``, the exact polygon clearance to the points valid at
  step ``t`` moved by ``t dt v``. If that score is below ``guard_threshold`` (or the current
  clearance below ``collision_threshold``), it is replaced by the best constant control of the
  grid ``{-max_reverse_speed} + guard_speeds`` x ``guard_turns`` turn rates in ``[-w_clip,
  w_clip]``: among those scoring at least ``guard_threshold`` the one ending nearest the reference
  at step ``K``, otherwise the highest score. With ``guard_unseen_speed = v_u > 0`` the safe
  candidates are first ranked by their *unseen margin* (capped at 0; :func:`_unseen_margin`),
  how far the robot would go into space that no view of the last ``guard_unseen_frames`` steps
  covered, eroded by ``v_u`` per second of age: a mover the sensor never saw may be there.
  Optionally (``guard_unseen_trigger``) a plan that reverses into such space triggers the guard.
  Guard speeds may reverse faster than
  ``max_reverse_speed`` (only here, checked against the remembered points behind). With
  ``guard_calm_reverse``, in a calm scene (no valid point faster than
  ``stall_break_static_speed`` within ``stall_break_radius``: :func:`is_calm`) the candidates
  follow the reverse-heading rule as NRMP does: none reverses while the robot is turned more
  than ``reverse_heading_limit`` off the route, where what lies behind was not on the ground just
  crossed and has left the 1 s history (a robot turned 100 degrees off the route backed into a
  static obstacle at 1 m/s); ``guard_calm_reverse_speed`` caps their reverse speed in a calm
  scene instead (or as well). With a mover near, backing away fast stays allowed. The chosen
  constant control becomes the next warm start. The guard replaces the escape candidates above.
* Otherwise the post-processed NRMP action. Reversing is limited to ``max_reverse_speed`` (the NRMP
  lower speed bound, default 0.3 m/s), far below the forward limit, because the lidar does not see
  behind. With ``reverse_heading_limit < pi`` the bound is 0 while the heading is more than that
  angle off the reference's (outside the final approach): a robot turned away from the route
  turns back instead of reversing along it blind (the planner's ``_reverse_bound``; the stall
  break's candidates follow the same bound).

Stall policy (the reference's local minimum: it parks about ``d_max`` in front of an obstacle).
The cost has true local minima -- wherever every move that gains tracking loses clearance below
``d_max`` (``-eta d`` outweighs the tracking pull, e.g. a 3 m gap for the 2 m robot) -- and the
warm-started PAN has spurious fixed points (a plan that keeps deferring its motion to the end of
the horizon, re-linearized about itself). A step is *stalled* when the progress rate along the
route is below ``stall_speed`` outside the final approach; the counter ``stall`` (steps) goes up
on stalled steps and down otherwise, capped at ``(stall_time + stall_relax_time) / dt``.

* Restart: every ``stall_time`` while ``stall >= stall_time / dt`` the warm start is discarded
  (nominal at rest, fresh ADMM state), a cheap multi-start of the local method.
* Margin relaxation: with ``r = clip((stall dt - stall_time) / stall_relax_time, 0, 1)`` NRMP
  uses ``d_max' = d_max + r (min(stall_d_max, d_max) - d_max)`` and ``q_s' = q_s (1 + r
  (stall_q_gain - 1))``; the hinge on ``d >= d_min`` still keeps the robot off obstacles. Progress
  lowers ``stall`` again, so the full margin comes back gradually.
* Break (``stall_break_time > 0``, acts through the guard; on in ``planner=mfneupan_static``):
  in a static scene neither of the above always helps. NRMP can keep the robot where every move
  loses clearance below the relaxed ``d_max``; or the guard, asked to keep ``guard_threshold``,
  picks the safe candidate ending nearest the reference, which is standing still when every safe
  candidate that moves backs away. Nothing in the scene will change either. So when ``stall`` has
  stayed at its cap for ``stall_break_time`` seconds with no valid point faster than
  ``stall_break_static_speed`` within ``stall_break_radius`` of the robot, the guard executes,
  for ``stall_break_steps`` steps, its candidate with the largest look-ahead score among those
  that keep ``guard_threshold`` and move (``v != 0``; reversing no faster than
  ``max_reverse_speed``: the robot cannot see behind, and its memory of what it saw there lasts
  only the history). Ranking them by the end nearest the reference instead, as the guard does
  (``stall_break_rank="reference"``), collided in 2 of 30 non_obs episodes with the 10-frame
  history alone (before the static-point memory), and with the memory once in 60 random_static
  and once in 60 non_obs episodes (``docs/static_worlds.md``, "Deadlocks");
  ``stall_break_clearance`` raises the look-ahead score the break's candidates must keep. Then
  NRMP plans again from the new pose, and another break follows if the robot stays stuck. A
  fast point near (a mover: waiting may help there, and backing away blind is how movers hit the
  robot) ends a break or prevents one. Without a safe candidate that moves, the guard's usual
  choice stands. The break needs a memory of what is behind longer than the stall: ``planner=mfneupan`` keeps the static-point memory
  (:mod:`mfneupan_jax.perception`, step 11), ``planner=mfneupan_static`` a 3 s history as well
  (``docs/static_worlds.md``).

Detour (the route itself passes through an obstacle, e.g. the corridor's baffles). Lateral offsets
``j detour_step``, ``|j detour_step| <= detour_max_offset``, of the whole reference (along the
left normal of each reference heading) are checked, while stalled (``stall >= stall_time / dt``),
against the current points (not moved; a detour is an escape, not a way to dodge movers): an
offset is *free* if the robot polygon at every shifted reference pose keeps ``detour_clearance``
(lower bound ``max_i (G_i q - h_i)`` of the distance). The route itself when free, else the free
offset nearest the previous one (ties: more clearance), else the previous one. Once the route is
blocked the offset is held until the progress passes the arc length of the farthest reference
state at that time (``offset_hold``): the lidar sees only the front, so the blocking obstacle
can leave the view before it is passed. When not stalled the offset is kept until the progress
passes ``offset_hold``, then dropped. No offset in the final approach. While stalled (not merely
detouring: that made the robot worse among movers), the reference headings get the line-of-sight correction ``atan2(-e, los_lookahead)`` (``e`` the
robot's signed lateral error to the shifted reference line at ``k = 0``): linearized at rest the
unicycle cannot move sideways, so a lateral error alone gives NRMP no reason to turn.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from mfneupan_jax.dune import DuneParams, dune_mu, polygon_clearance
from mfneupan_jax.robot import rollout, rotation, to_robot_frame, unicycle_step

if TYPE_CHECKING:
    from mfneupan_jax.planner import PlannerConfig

__all__ = [
    "min_clearance", "guard_controls", "lookahead_clearance", "guard_choice", "polygon_samples",
    "unseen_margin", "shift_reference", "detour_offset", "Stall", "stall_update", "los_turn",
    "remember_sensor_pose", "fast_point_near", "is_calm", "StallBreak", "stall_break", "Action", "guard", "escape",
    "stop_rule",
]


def min_clearance(dune: DuneParams, poses, pts, valid):
    """Minimum DUNE distance over valid ``pts: (N, 2)`` for each of ``poses: (C, 3)`` -> ``(C,)``."""
    world = jnp.broadcast_to(pts[None], (poses.shape[0],) + pts.shape)
    q = to_robot_frame(world, poses)
    mu = dune_mu(dune, q)
    dist = jnp.sum(mu * (q @ dune.G.T - dune.h[None, None, :]), axis=-1)
    dist = jnp.where(valid[None, :] & jnp.isfinite(dist), dist, jnp.inf)
    return jnp.min(dist, axis=-1)


def guard_controls(cfg: "PlannerConfig", dtype):
    """The guard's constant controls: ``{-max_reverse_speed} + guard_speeds`` x ``guard_turns``
    turn rates evenly in ``[-w_clip, w_clip]`` -> ``(C, 2)``."""
    speeds = sorted({-float(cfg.max_reverse_speed), *map(float, cfg.guard_speeds)})
    n = cfg.guard_turns
    turns = [0.0] if n == 1 else [cfg.w_clip * (2.0 * i / (n - 1) - 1.0) for i in range(n)]
    return jnp.asarray([[v, w] for v in speeds for w in turns], dtype)


def lookahead_clearance(cfg: "PlannerConfig", dune: DuneParams, traj, world, step_valid):
    """Guard score of trajectories ``traj: (C, T+1, 3)``: ``min_t`` over steps ``1..K`` of the
    exact clearance of the robot polygon at ``traj[:, t]`` to the points valid at step ``t``
    (``world[t]``, moved by ``t dt v``) plus ``guard_slack t dt`` -> ``(C,)``."""
    K = cfg.guard_horizon
    R = rotation(traj[:, 1:K + 1, 2])  # (C, K, 2, 2)
    rel = world[None, 1:K + 1] - traj[:, 1:K + 1, None, :2]  # (C, K, N, 2)
    q = jnp.einsum("ctji,ctnj->ctni", R, rel)
    d = polygon_clearance(q, dune.G, dune.h)
    d = jnp.min(jnp.where(step_valid[None, 1:K + 1], d, jnp.inf), axis=-1)  # (C, K)
    slack = cfg.guard_slack * cfg.step_time * jnp.arange(1, K + 1, dtype=d.dtype)
    return jnp.min(d + slack[None], axis=-1)


def guard_choice(cfg: "PlannerConfig", clear, gap, margin=None):
    """Index of the guard's pick among candidates with look-ahead scores ``clear: (C,)``, end
    distances ``gap: (C,)`` to the reference and optional unseen margins ``(C,)``: among those
    with ``clear >= guard_threshold`` the smallest ``gap`` (with margins: the largest
    ``min(margin, 0) - 1e-3 gap``); when none is safe, the largest ``clear``."""
    safe = clear >= cfg.guard_threshold
    if margin is None:
        return jnp.argmax(jnp.where(safe, cfg.guard_threshold - 1e-3 * gap, clear))
    pref = jnp.minimum(margin, 0.0) - 1e-3 * gap
    return jnp.where(jnp.any(safe), jnp.argmax(jnp.where(safe, pref, -jnp.inf)), jnp.argmax(clear))


def polygon_samples(G, h):
    """Vertices and edge midpoints ``(2E, 2)`` of the convex polygon ``G q <= h`` whose rows
    are its edges in order (:func:`mfneupan_jax.robot.polygon_halfspaces`)."""
    G1, h1 = jnp.roll(G, -1, axis=0), jnp.roll(h, -1)
    det = G[:, 0] * G1[:, 1] - G[:, 1] * G1[:, 0]
    verts = jnp.stack([h * G1[:, 1] - G[:, 1] * h1, G[:, 0] * h1 - h * G1[:, 0]], -1) / det[:, None]
    return jnp.concatenate([verts, 0.5 * (verts + jnp.roll(verts, -1, axis=0))], axis=0)


def unseen_margin(cfg: "PlannerConfig", dune: DuneParams, traj, seen_poses, seen_valid):
    """Unseen margin of trajectories ``traj: (C, T+1, 3)`` over steps ``1..K`` -> ``(C,)``.

    A mover the sensor has not seen moves at most ``v_u = guard_unseen_speed``. If a point ``x``
    lay inside the field of view of the frame ``k`` steps old, at depth ``s_k(x)`` (signed
    distance to the view's boundary: ``min(rho sin(alpha - |phi|), range - rho)`` for bearing
    ``phi`` and range ``rho`` from that sensor pose, ``alpha`` the half angle; the edge term
    clipped to ``rho`` and dropped for ``alpha >= pi``), no unseen mover can be at ``x`` ``t``
    steps ahead while ``s_k(x) - v_u (k + t) dt >= 0``. The margin of a pose is
    ``min_x max_k (s_k(x) - v_u (k + t) dt)`` over the robot polygon's vertices and edge
    midpoints ``x``; a trajectory's is its minimum over the steps. Movers hidden behind other
    obstacles inside the view are not modelled (only the field of view).
    """
    K = cfg.guard_horizon
    dt = cfg.step_time
    dtype = traj.dtype
    samp = polygon_samples(dune.G.astype(dtype), dune.h.astype(dtype))  # (P, 2)
    R = rotation(traj[:, 1:K + 1, 2])  # (C, K, 2, 2)
    X = traj[:, 1:K + 1, None, :2] + jnp.einsum("ckij,pj->ckpi", R, samp)  # (C, K, P, 2)
    rel = X[..., None, :] - seen_poses[None, None, None, :, :2]  # (C, K, P, S, 2)
    c = jnp.cos(seen_poses[:, 2])[None, None, None]
    s = jnp.sin(seen_poses[:, 2])[None, None, None]
    fwd = rel[..., 0] * c + rel[..., 1] * s
    lat = -rel[..., 0] * s + rel[..., 1] * c
    rho = jnp.sqrt(fwd * fwd + lat * lat)
    depth = cfg.guard_unseen_fov_range - rho
    alpha = float(cfg.guard_unseen_fov_half_angle)
    if alpha < math.pi:
        phi = jnp.arctan2(lat, fwd)
        edge = rho * jnp.sin(jnp.clip(alpha - jnp.abs(phi), -math.pi / 2, math.pi / 2))
        depth = jnp.minimum(depth, edge)
    S = seen_poses.shape[0]
    age = dt * (jnp.arange(S, dtype=dtype)[None, :] + jnp.arange(1, K + 1, dtype=dtype)[:, None])
    m = depth - cfg.guard_unseen_speed * age[None, :, None, :]  # (C, K, P, S)
    m = jnp.where(seen_valid[None, None, None], m, jnp.asarray(-1e3, dtype))
    return jnp.min(jnp.max(m, axis=-1), axis=(1, 2))


def shift_reference(s_ref, offset):
    """Moves the reference states ``offset`` metres to the left of their headings."""
    th = s_ref[:, 2]
    normal = jnp.stack([-jnp.sin(th), jnp.cos(th)], axis=-1)
    return jnp.concatenate([s_ref[:, :2] + offset * normal, s_ref[:, 2:]], axis=1)


def detour_offset(
    cfg: "PlannerConfig", dune: DuneParams, ref, offset_prev, hold, pts, valid, choose
):
    """Lateral offset of the reference (see "Detour" above).

    Returns ``(offset, hold)``: the offset and the progress before which it is kept. A new offset
    is chosen only when ``choose`` (stalled); otherwise the previous one is kept until the
    progress passes ``hold``, then the route itself is used.

    Candidates ``j * detour_step`` for ``|j * detour_step| <= detour_max_offset``; a candidate is
    free if the robot polygon at every shifted reference pose keeps at least ``detour_clearance``
    to the valid ``pts`` (lower bound ``max_i (G_i q - h_i)`` of the distance, ``G`` unit rows).
    The route itself (0) when free and the progress has passed ``hold``, else the free candidate
    nearest the previous offset (ties: more clearance), else the previous offset. While the route
    is blocked, ``hold`` is the arc length of the last reference state: the lidar sees only the
    front, so a blocked stretch may drop out of view before the robot has passed it. The final
    approach uses the route itself.
    """
    n = int(math.floor(cfg.detour_max_offset / cfg.detour_step + 1e-9))
    dtype = ref.s_ref.dtype
    offset_prev = jnp.asarray(offset_prev, dtype)
    hold_prev = jnp.asarray(hold, dtype)

    def choose_offset(_):
        offs = cfg.detour_step * jnp.arange(-n, n + 1, dtype=dtype)  # (C,)
        poses = jax.vmap(lambda o: shift_reference(ref.s_ref, o))(offs)  # (C, T+1, 3)
        C, T1 = poses.shape[0], poses.shape[1]
        flat = poses.reshape(C * T1, 3)
        # Edge margins G_k R^T (o - p) - h_k = n_k . o - (n_k . p + h_k) with the world-frame
        # normals n_k = R G_k^T: one (C T1 E, 2) x (2, N) product instead of a transform per pair.
        normals = jnp.einsum("cij,kj->cki", rotation(flat[:, 2]), dune.G)  # (C T1, E, 2)
        offset_k = jnp.einsum("cki,ci->ck", normals, flat[:, :2]) + dune.h[None, :]
        E = dune.G.shape[0]
        margins = (normals.reshape(-1, 2) @ pts.T).reshape(C * T1, E, -1) - offset_k[..., None]
        sd = jnp.max(margins, axis=1)  # (C T1, N) lower bound of the distance
        sd = jnp.where(valid[None, :], sd, jnp.inf)
        clear = jnp.min(sd.reshape(C, T1 * pts.shape[0]), axis=-1)  # (C,)
        free = clear >= cfg.detour_clearance
        score = jnp.abs(offs - offset_prev) - 1e-3 * jnp.minimum(clear, 10.0)
        best = offs[jnp.argmin(jnp.where(free, score, jnp.inf))]
        blocked = ~free[n]
        horizon_end = ref.progress + cfg.receding * cfg.step_time * cfg.ref_speed
        new_hold = jnp.where(blocked, jnp.maximum(hold_prev, horizon_end), hold_prev)
        keep = blocked | (ref.progress < new_hold)
        chosen = jnp.where(keep, jnp.where(jnp.any(free), best, offset_prev), 0.0)
        return chosen.astype(dtype), new_hold.astype(dtype)

    def keep_offset(_):
        kept = jnp.where(ref.progress < hold_prev, offset_prev, 0.0)
        return kept.astype(dtype), hold_prev

    # The candidate check runs only while stalled (unbatched: a real branch).
    new, hold = lax.cond(choose, choose_offset, keep_offset, None)
    final = ref.remaining <= cfg.approach_radius
    return jnp.where(final, 0.0, new).astype(dtype), hold.astype(dtype)


class Stall(NamedTuple):
    """Stall counter after a step and what it implies ("Stall policy")."""

    stall: jax.Array  # int32 counter (steps)
    restart: jax.Array  # bool, discard the warm start this step
    relax: jax.Array  # in [0, 1], how far d_max and q_s are relaxed
    long: jax.Array  # bool, stalled for at least stall_time (detour and line of sight active)
    cap: int  # static cap of the counter


def stall_update(cfg: "PlannerConfig", stall, step_count, progress_prev, ref) -> Stall:
    """The stall counter: +1 on a step whose progress rate is below ``stall_speed`` outside the
    final approach, -1 otherwise, within ``[0, cap]``; off with ``stall_policy=False``."""
    dt = cfg.step_time
    dtype = ref.progress.dtype
    rate = (ref.progress - progress_prev) / dt
    stalled = (rate < cfg.stall_speed) & (ref.remaining > cfg.approach_radius) & cfg.stall_policy
    period = max(1, round(cfg.stall_time / dt))
    cap = period + max(1, round(cfg.stall_relax_time / dt))
    stall = jnp.clip(stall + jnp.where(stalled, 1, -1), 0, cap).astype(jnp.int32)
    restart = stalled & (stall >= period) & ((step_count + 1) % period == 0)
    relax = jnp.clip(
        (stall.astype(dtype) * dt - cfg.stall_time) / cfg.stall_relax_time, 0.0, 1.0
    )
    return Stall(stall, restart, relax, stall >= period, cap)


def los_turn(cfg: "PlannerConfig", pose, s_ref, long_stall, remaining):
    """Line-of-sight heading correction ``atan2(-e, los_lookahead)`` while stalled (0 otherwise):
    at rest the linearized unicycle cannot move sideways, so a lateral error ``e`` alone gives
    NRMP no reason to turn; this aims the reference headings back at the line."""
    los = long_stall & (remaining > cfg.approach_radius)
    th0 = s_ref[0, 2]
    lat = jnp.dot(pose[:2] - s_ref[0, :2], jnp.stack([-jnp.sin(th0), jnp.cos(th0)]))
    return jnp.where(los, jnp.arctan2(-lat, cfg.los_lookahead), 0.0)


def remember_sensor_pose(cfg: "PlannerConfig", pose, seen_poses, seen_valid):
    """The sensor's pose joins the memory of viewpoints (newest first) for the unseen margin."""
    if cfg.guard_unseen_speed <= 0:
        return seen_poses, seen_valid
    dtype = pose.dtype
    ox, oy, oth = cfg.guard_unseen_sensor
    sensor = jnp.concatenate([pose[:2] + rotation(pose[2]) @ jnp.asarray([ox, oy], dtype),
                              pose[2:] + oth])
    seen_poses = jnp.concatenate([sensor[None], seen_poses[:-1]], axis=0)
    seen_valid = jnp.concatenate([jnp.ones((1,), bool), seen_valid[:-1]], axis=0)
    return seen_poses, seen_valid


def fast_point_near(pose, pts, vel, valid, radius, speed):
    """True when a valid point faster than ``speed`` lies within ``radius`` of the robot."""
    near = jnp.sum((pts - pose[None, :2]) ** 2, axis=-1) <= radius ** 2
    fast = jnp.sum(vel ** 2, axis=-1) > speed ** 2
    return jnp.any(valid & near & fast)


def is_calm(cfg: "PlannerConfig", pose, pts, vel, valid):
    """True when no valid point faster than ``stall_break_static_speed`` lies within
    ``stall_break_radius`` of the robot: nothing near moves, so waiting changes nothing and
    backing away is blind (the stall break, ``guard_calm_reverse``)."""
    return ~fast_point_near(pose, pts, vel, valid, cfg.stall_break_radius,
                            cfg.stall_break_static_speed)


class StallBreak(NamedTuple):
    stuck: jax.Array  # int32, steps at the stall cap without a break
    break_left: jax.Array  # int32, steps of the running break left
    breaking: jax.Array  # bool, a break runs this step


def stall_break(cfg: "PlannerConfig", state, stall, cap: int, pose, pts, vel, valid,
                is_arrived) -> StallBreak:
    """Stall break ("Stall policy"): stalled at the counter's cap for ``stall_break_time`` with
    no moving point near, a static scene will not change by itself: for ``stall_break_steps``
    steps the guard executes its safest candidate that moves."""
    if cfg.stall_break_time <= 0:
        return StallBreak(state.stuck, state.break_left, jnp.zeros((), bool))
    dt = cfg.step_time
    calm = is_calm(cfg, pose, pts, vel, valid)
    stuck = jnp.where((stall >= cap) & (state.break_left == 0), state.stuck + 1, 0)
    start = (stuck >= max(1, round(cfg.stall_break_time / dt))) & calm & ~is_arrived
    breaking = ((state.break_left > 0) | start) & calm & ~is_arrived
    break_left = jnp.where(start, cfg.stall_break_steps, state.break_left)
    break_left = jnp.where(breaking, break_left - 1, 0).astype(jnp.int32)
    stuck = jnp.where(start, 0, stuck).astype(jnp.int32)
    return StallBreak(stuck, break_left, breaking)


class Action(NamedTuple):
    """What the output policy executes."""

    action: jax.Array  # (2,) [v, w]
    escaped: jax.Array  # bool, NRMP's action was replaced
    stop: jax.Array  # bool, the command is a stop (no safe move)
    danger: jax.Array  # bool, the policy was triggered
    u_next: jax.Array  # (T, 2) next warm-start controls
    s_next: jax.Array  # (T+1, 3) and their rollout


def guard(cfg: "PlannerConfig", dune: DuneParams, pose, action, u_opt, s_opt, min_distance,
          world, step_valid, s_ref, seen_poses, seen_valid, breaking, is_arrived,
          v_lo=None, calm=None) -> Action:
    """The guard ("Stop / escape policy"): the executed plan checked over the next
    ``guard_horizon`` steps against the points moved by ``t dt v``; a plan that comes closer than
    ``guard_threshold`` is replaced by the best of a grid of constant controls. ``v_lo``: the
    step's reverse bound for the stall break's candidates (default ``-max_reverse_speed``); with
    ``guard_calm_reverse``, while ``calm`` (:func:`is_calm`) and ``v_lo = 0`` no candidate
    reverses; with ``guard_calm_reverse_speed``, while ``calm`` none reverses faster."""
    T, dt = cfg.receding, cfg.step_time
    dtype = action.dtype
    thr = cfg.collision_threshold
    Kg = cfg.guard_horizon
    u_plan = jnp.concatenate([action[None], u_opt[1:]], axis=0)
    s_plan = rollout(pose, u_plan, dt)
    plan_clear = lookahead_clearance(cfg, dune, s_plan[None], world, step_valid)[0]
    danger = (min_distance < thr) | (plan_clear < cfg.guard_threshold)
    if cfg.stall_break_time > 0:
        danger = danger | breaking
    unseen = cfg.guard_unseen_speed > 0
    if unseen and cfg.guard_unseen_trigger:
        plan_unseen = unseen_margin(cfg, dune, s_plan[None], seen_poses, seen_valid)[0]
        danger = danger | ((plan_unseen < 0) & jnp.any(u_plan[:cfg.guard_horizon, 0] < 0))

    def replace(args):
        u_plan, s_plan, plan_clear = args
        cands = guard_controls(cfg, dtype)  # (C, 2)
        u_c = jnp.broadcast_to(cands[:, None, :], (cands.shape[0], T, 2))
        s_c = jax.vmap(rollout, in_axes=(None, 0, None))(pose, u_c, dt)
        u_all = jnp.concatenate([u_plan[None], u_c], axis=0)  # (1 + C, T, 2)
        traj = jnp.concatenate([s_plan[None], s_c], axis=0)
        clear = jnp.concatenate(
            [plan_clear[None], lookahead_clearance(cfg, dune, s_c, world, step_valid)])
        # Among plans that keep guard_threshold: the one ending nearest the reference
        # (with guard_unseen_speed: first the one going least into unseen space);
        # otherwise the largest clearance.
        gap = jnp.linalg.norm(traj[:, Kg, :2] - s_ref[Kg, :2][None], axis=-1)
        margin = (unseen_margin(cfg, dune, traj, seen_poses, seen_valid) if unseen
                  else None)
        lo = -cfg.max_reverse_speed if v_lo is None else v_lo
        if cfg.guard_calm_reverse or cfg.guard_calm_reverse_speed is not None:
            # (calm: the reverse-heading rule -- none reverses while v_lo = 0 -- and/or a cap on
            # the reverse speed; the plan itself, index 0, obeys the step's bound already)
            if calm is None:
                raise ValueError("guard_calm_reverse / guard_calm_reverse_speed need calm")
            ok = jnp.ones(cands.shape[:1], bool)
            if cfg.guard_calm_reverse:
                ok = ok & ((cands[:, 0] >= 0.0) | (lo < 0.0))
            if cfg.guard_calm_reverse_speed is not None:
                ok = ok & (cands[:, 0] >= -cfg.guard_calm_reverse_speed)
            allowed = jnp.concatenate([jnp.ones((1,), bool), ok | ~calm])
            clear = jnp.where(allowed, clear, -jnp.inf)
        choice = guard_choice(cfg, clear, gap, margin)
        if cfg.stall_break_time > 0:
            # (moving, and reversing no faster than NRMP may: a break backs away blind)
            moves = (cands[:, 0] != 0.0) & (cands[:, 0] >= lo)
            moves = jnp.concatenate([jnp.zeros((1,), bool), moves])
            keep = cfg.guard_threshold if cfg.stall_break_clearance is None else cfg.stall_break_clearance
            eligible = moves & (clear >= keep)
            score = clear if cfg.stall_break_rank == "clearance" else -gap
            pick = jnp.argmax(jnp.where(eligible, score, -jnp.inf))
            choice = jnp.where(breaking & jnp.any(eligible), pick, choice)
        chosen = u_all[choice]
        stop = (choice > 0) & jnp.all(chosen[0] == 0.0)
        return chosen[0], choice > 0, stop, chosen, traj[choice]

    # (not triggered: the executed action, NRMP's plan and its rollout as the warm start)
    action, escaped, stop_now, u_next, s_next = lax.cond(
        danger & ~is_arrived, replace,
        lambda args: (action, jnp.array(False), jnp.array(False), u_opt, s_opt),
        (u_plan, s_plan, plan_clear),
    )
    return Action(action, escaped, stop_now, danger, u_next, s_next)


def escape(cfg: "PlannerConfig", dune: DuneParams, pose, action, u_opt, s_opt, min_distance,
           world, step_valid, is_arrived) -> Action:
    """Without the guard: the escape candidates of "Stop / escape policy", or with
    ``stop_policy="stop"`` the reference's rule (:func:`stop_rule`)."""
    if cfg.stop_policy == "stop":
        danger, candidates = stop_rule(cfg, min_distance)
    else:
        danger, candidates = _escape_candidates(cfg, dune, pose, action, min_distance, world,
                                                step_valid)
    action, escaped, stop_now = lax.cond(
        danger & ~is_arrived, candidates, lambda a: (a, jnp.array(False), jnp.array(False)),
        action
    )
    return Action(action, escaped, stop_now, danger, u_opt, s_opt)


def _escape_candidates(cfg: "PlannerConfig", dune: DuneParams, pose, action, min_distance, world,
                       step_valid):
    """``(danger, policy)`` of the escape: danger when the clearance now or one step ahead is
    below ``collision_threshold``; the policy keeps the action with ``|v|`` capped to
    ``escape_speed`` if it loses no clearance, else the best of the fixed candidates."""
    dt = cfg.step_time
    dtype = action.dtype
    thr = cfg.collision_threshold
    # Predicted clearance one step ahead (points moved by dt v): NRMP's obstacle rows model
    # the position only, so a turn that swings a corner into an obstacle must be caught here.
    next_valid = step_valid[1]
    predicted = min_clearance(
        dune, unicycle_step(pose, action, dt)[None], world[1], next_valid)[0]
    danger = jnp.minimum(min_distance, predicted) < thr
    floor = jnp.minimum(min_distance, thr)

    def candidates(action):
        capped = action.at[0].set(jnp.clip(action[0], -cfg.escape_speed, cfg.escape_speed))
        e, wc = cfg.escape_speed, cfg.w_clip
        cands = jnp.stack(
            [capped, jnp.array([e, 0.0]), jnp.array([-e, 0.0]), jnp.array([0.0, wc]),
             jnp.array([0.0, -wc]), jnp.zeros((2,))]
        ).astype(dtype)
        nxt = unicycle_step(jnp.broadcast_to(pose, (cands.shape[0], 3)), cands, dt)
        clear = min_clearance(dune, nxt, world[1], next_valid)
        ok = clear[0] >= floor
        best = jnp.argmax(clear[1:]) + 1
        choice = jnp.where(ok, 0, best)
        return cands[choice], choice > 0, choice == cands.shape[0] - 1

    return danger, candidates


def stop_rule(cfg: "PlannerConfig", min_distance):
    """The reference NeuPAN's rule (``stop_policy="stop"``): exactly ``[0, 0]`` while the
    current clearance is below ``collision_threshold``. Returns ``(danger, policy)``."""
    danger = min_distance < cfg.collision_threshold
    return danger, lambda a: (jnp.zeros_like(a), jnp.array(False), jnp.array(True))
