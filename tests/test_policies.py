"""The planner's policies (mfneupan_jax.policies) on their own: the guard's candidates, score and
choice, the unseen margin, the stall counter, the line-of-sight turn, the detour offset, the
escape candidates and the reference's stop rule, against brute-force or hand-checked values."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfneupan_jax import planner as pl
from mfneupan_jax import policies as P
from mfneupan_jax.dune import load_dune
from mfneupan_jax.robot import make_robot, point_polygon_distance, rollout

CFG = pl.PlannerConfig()
ROBOT = make_robot(length=1.6, width=2.0)

# The policies jitted with the config static, as the planner runs them (op by op, each call
# compiled dozens of small programs).
_lookahead_clearance = jax.jit(P.lookahead_clearance, static_argnums=0)
_unseen_margin = jax.jit(P.unseen_margin, static_argnums=0)
_stall_update = jax.jit(P.stall_update, static_argnums=0)
_detour_offset = jax.jit(P.detour_offset, static_argnums=0)
_escape = jax.jit(P.escape, static_argnums=0)
_reference = jax.jit(pl._reference, static_argnums=0)


@pytest.fixture(scope="module")
def dune():
    return load_dune()[0]


def _true_clearance(pose, points):
    c, s = math.cos(pose[2]), math.sin(pose[2])
    R = np.array([[c, -s], [s, c]])
    local = (np.asarray(points) - pose[:2]) @ R  # R^T (o - p) row-wise
    return float(np.min(point_polygon_distance(local, ROBOT.vertex_array)))


def test_guard_controls_grid():
    cfg = pl.PlannerConfig(guard_horizon=10, guard_speeds=(1.0, -1.0, 0.0), guard_turns=3)
    u = np.asarray(P.guard_controls(cfg, jnp.float32))
    speeds = sorted({-CFG.max_reverse_speed, -1.0, 0.0, 1.0})
    expect = [[v, w] for v in speeds for w in (-cfg.w_clip, 0.0, cfg.w_clip)]
    np.testing.assert_allclose(u, expect, atol=1e-6)
    with pytest.raises(ValueError, match="guard_horizon"):
        pl.PlannerConfig(guard_horizon=CFG.receding + 1)
    with pytest.raises(ValueError, match="guard_speeds"):
        pl.PlannerConfig(guard_horizon=5, guard_speeds=(0.0, CFG.speed_limit + 1.0))
    # the guard's speeds are checked only when it is on
    pl.PlannerConfig(ref_speed=0.5, guard_speeds=(0.0, 2.0))


def test_guard_lookahead_clearance_is_exact(dune):
    """The guard's score against a brute-force numpy reference: the exact point-to-polygon
    distance at each pose, points moved by t dt v, per-step validity, plus the time slack."""
    rng = np.random.default_rng(3)
    cfg = pl.PlannerConfig(guard_horizon=6, guard_slack=0.2)
    T, dt = cfg.receding, cfg.step_time
    u = np.stack([rng.uniform(-0.3, 2.0, (4, T)), rng.uniform(-2, 2, (4, T))], axis=-1)
    traj = np.stack([np.asarray(rollout(jnp.zeros(3), jnp.asarray(ui), dt)) for ui in u])
    ang = rng.uniform(0, 2 * np.pi, 9)
    pts = np.stack([4.0 * np.cos(ang), 4.0 * np.sin(ang)], axis=1) * rng.uniform(1.0, 1.5, (9, 1))
    vel = rng.uniform(-1.5, 1.5, (9, 2))
    world = pts[None] + (np.arange(T + 1) * dt)[:, None, None] * vel[None]
    valid = rng.random((T + 1, 9)) > 0.3
    valid[:, 0] = True
    score = _lookahead_clearance(
        cfg, dune, jnp.asarray(traj, jnp.float32), jnp.asarray(world, jnp.float32), jnp.asarray(valid))
    for c in range(4):
        per_step = [
            _true_clearance(traj[c, t], world[t][valid[t]]) for t in range(1, cfg.guard_horizon + 1)
        ]
        slack = cfg.guard_slack * dt * np.arange(1, cfg.guard_horizon + 1)
        assert float(score[c]) == pytest.approx(min(np.asarray(per_step) + slack), abs=1e-4)


# ------------------------------------------------------------------------ guard: unseen margin


def _sector_depth(x, pose, alpha, rng):
    """Brute force: distance from ``x`` to the boundary of the sensor's view at ``pose`` (densely
    sampled range arc and edge rays), signed positive inside, for points inside only."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    rel = np.array([c * (x[0] - pose[0]) + s * (x[1] - pose[1]),
                    -s * (x[0] - pose[0]) + c * (x[1] - pose[1])])
    ang = np.linspace(-min(alpha, math.pi), min(alpha, math.pi), 4001)
    bnd = [rng * np.stack([np.cos(ang), np.sin(ang)], 1)]
    if alpha < math.pi:
        r = np.linspace(0.0, rng, 4001)[:, None]
        bnd += [r * np.array([[math.cos(a), math.sin(a)]]) for a in (alpha, -alpha)]
    return float(np.min(np.linalg.norm(np.concatenate(bnd) - rel, axis=1)))


@pytest.mark.parametrize("alpha", [math.pi / 2, 2.0, math.pi])
def test_unseen_margin_matches_brute_force(dune, alpha):
    """Where the robot stays inside some remembered view, the unseen margin equals
    ``min_x max_k (depth_k(x) - v_u (k + t) dt)`` with the depth measured by brute force."""
    cfg = pl.PlannerConfig(guard_horizon=4, guard_unseen_speed=0.7, guard_unseen_frames=3,
                           guard_unseen_fov_half_angle=alpha, guard_unseen_fov_range=6.0)
    dt, K = cfg.step_time, cfg.guard_horizon
    rng = np.random.default_rng(0)
    samples = np.asarray(P.polygon_samples(dune.G, dune.h))
    checked = 0
    for _ in range(30):
        u = np.stack([rng.uniform(0.0, 2.0, cfg.receding), rng.uniform(-1, 1, cfg.receding)], -1)
        start = np.array([0.0, 0.0, rng.uniform(-0.3, 0.3)])
        traj = np.asarray(rollout(jnp.asarray(start), jnp.asarray(u), dt))
        seen = np.stack([[-rng.uniform(0, 3), rng.uniform(-1, 1), rng.uniform(-0.5, 0.5)]
                         for _ in range(3)])
        valid = np.array([True, rng.random() > 0.3, True])
        got = float(_unseen_margin(cfg, dune, jnp.asarray(traj[None], jnp.float32),
                                      jnp.asarray(seen, jnp.float32), jnp.asarray(valid))[0])
        best = []
        for t in range(1, K + 1):
            c, s = math.cos(traj[t, 2]), math.sin(traj[t, 2])
            for q in samples:
                x = traj[t, :2] + np.array([c * q[0] - s * q[1], s * q[0] + c * q[1]])
                per = []
                for k in np.flatnonzero(valid):
                    rel = x - seen[k, :2]
                    phi = math.atan2(rel[1], rel[0]) - seen[k, 2]
                    phi = (phi + math.pi) % (2 * math.pi) - math.pi
                    if np.linalg.norm(rel) <= 6.0 and abs(phi) <= alpha:
                        per.append(_sector_depth(x, seen[k], alpha, 6.0) - 0.7 * (k + t) * dt)
                best.append(max(per) if per else None)
        if all(b is not None for b in best):  # inside some view everywhere: exact
            assert got == pytest.approx(min(best), abs=2e-3)
            checked += 1
        else:  # some sample point outside every view: a negative margin
            assert got < 0
    assert checked >= 5


def test_unseen_margin_analytic_cases(dune):
    """A robot (1.6 m x 2 m, sensor at its centre, 180-degree view) at rest, seen only now: its
    rear corners lie 0.8 m behind the view's edge; a view backwards one step ago covers them; a
    full view covers everything within range; driving ahead at 4 m/s leaves the rear covered."""
    cfg = pl.PlannerConfig(guard_horizon=10, guard_unseen_speed=1.0, guard_unseen_frames=3)
    K, dt = cfg.guard_horizon, cfg.step_time
    rest = jnp.zeros((1, cfg.receding + 1, 3), jnp.float32)
    only_now = jnp.array([True, False, False])
    seen = jnp.zeros((3, 3), jnp.float32)
    margin = lambda c, traj, sp, sv: float(_unseen_margin(c, dune, traj, sp, sv)[0])
    assert margin(cfg, rest, seen, only_now) == pytest.approx(-0.8 - 1.0 * K * dt, abs=1e-4)
    back = seen.at[1, 2].set(math.pi)
    # the side midpoints sit on both views' edges: depth 0, oldest-first erosion at t = K
    assert margin(cfg, rest, back, jnp.array([True, True, False])) == pytest.approx(
        -1.0 * K * dt, abs=1e-4)
    full = pl.PlannerConfig(guard_horizon=10, guard_unseen_speed=1.0, guard_unseen_frames=3,
                            guard_unseen_fov_half_angle=math.pi)
    corner = math.hypot(0.8, 1.0)
    assert margin(full, rest, seen, only_now) == pytest.approx(10.0 - corner - K * dt, abs=1e-4)
    u = jnp.tile(jnp.array([[4.0, 0.0]]), (cfg.receding, 1))
    drive = rollout(jnp.zeros(3), u, dt)[None].astype(jnp.float32)
    past = jnp.array([[-0.8, 0.0, 0.0], [-1.2, 0.0, 0.0], [-1.6, 0.0, 0.0]], jnp.float32)
    # the worst point is a rear corner at t = 1: 0.4 - 0.8 + 1.6 ahead of the oldest view
    assert margin(cfg, drive, past, jnp.ones(3, bool)) == pytest.approx(
        0.4 - 0.8 + 1.6 - 1.0 * (2 + 1) * dt, abs=1e-4)


def test_guard_choice_prefers_seen_space():
    """Among safe candidates the unseen margin (capped at 0) comes first, then the end distance
    to the reference; with no safe candidate the clearance alone decides; without margins the
    original rule."""
    cfg = pl.PlannerConfig(guard_horizon=10, guard_unseen_speed=1.0)
    clear = jnp.array([0.5, 0.5, 0.5, 0.1])
    gap = jnp.array([1.0, 3.0, 2.0, 0.0])
    choose = lambda *a: int(P.guard_choice(cfg, *a))
    assert choose(clear, gap) == 0
    assert choose(clear, gap, jnp.array([-1.0, 0.2, -0.5, 5.0])) == 1
    assert choose(clear, gap, jnp.array([0.3, 0.2, 0.1, 5.0])) == 0  # all covered: nearest
    assert choose(jnp.array([0.1, 0.15, 0.05, 0.0]), gap, jnp.array([5.0, -3.0, 5.0, 5.0])) == 1


def test_remember_sensor_pose_is_a_ring_newest_first():
    """``seen_poses``: the sensor's poses (the mount offset applied), newest first, the oldest
    dropped; without the unseen margin nothing is remembered."""
    cfg = pl.PlannerConfig(guard_horizon=10, guard_unseen_speed=1.0, guard_unseen_frames=3,
                           guard_unseen_sensor=(0.5, 0.0, 0.1))
    seen, valid = jnp.zeros((3, 3)), jnp.zeros((3,), bool)
    poses = [(0.0, 0.0, 0.0), (0.2, 0.0, math.pi / 2), (1.0, 1.0, math.pi), (2.0, 0.0, 0.0)]
    for p in poses[:2]:
        seen, valid = P.remember_sensor_pose(cfg, jnp.asarray(p), seen, valid)
    np.testing.assert_array_equal(np.asarray(valid), [True, True, False])
    np.testing.assert_allclose(np.asarray(seen[:2]), [[0.2, 0.5, math.pi / 2 + 0.1], [0.5, 0.0, 0.1]],
                               atol=1e-6)
    for p in poses[2:]:
        seen, valid = P.remember_sensor_pose(cfg, jnp.asarray(p), seen, valid)
    assert np.asarray(valid).all()
    np.testing.assert_allclose(np.asarray(seen), [[2.5, 0.0, 0.1], [0.5, 1.0, math.pi + 0.1],
                                                  [0.2, 0.5, math.pi / 2 + 0.1]], atol=1e-6)
    off = pl.PlannerConfig()
    same = P.remember_sensor_pose(off, jnp.ones(3), jnp.zeros((off.guard_unseen_frames, 3)),
                                  jnp.zeros((off.guard_unseen_frames,), bool))
    assert not np.asarray(same[1]).any()
    with pytest.raises(ValueError, match="guard_unseen"):
        pl.PlannerConfig(guard_unseen_speed=-1.0)
    with pytest.raises(ValueError, match="guard_horizon"):
        pl.PlannerConfig(guard_unseen_speed=1.0)  # the guard is off
    with pytest.raises(ValueError, match="guard_unseen"):
        pl.PlannerConfig(guard_unseen_fov_range=0.0)


def _ref(cfg, pose=(0.0, 0.0, 0.0), progress=0.0, end=20.0):
    path = pl.make_path(cfg, [[0.0, 0.0, 0.0], [end, 0.0, 0.0]])
    return _reference(cfg, path, jnp.asarray(pose, jnp.float32), jnp.float32(progress))


def test_stall_counter_restart_and_relaxation():
    """+1 per stalled step up to its cap, restarts every stall_time, relaxation ramps 0 -> 1
    over stall_relax_time; progress counts it down; off with stall_policy=False."""
    cfg = pl.PlannerConfig(stall_time=0.5, stall_relax_time=1.0)
    ref = _ref(cfg)  # at rest at the start: progress rate 0
    stall, restarts = jnp.int32(0), []
    for k in range(20):
        st = _stall_update(cfg, stall, jnp.int32(k), ref.progress, ref)
        restarts.append(bool(st.restart))
        stall = st.stall
    assert st.cap == 5 + 10 and int(st.stall) == 15 and bool(st.long)
    assert float(st.relax) == pytest.approx(1.0)
    assert [k for k, r in enumerate(restarts) if r] == [4, 9, 14, 19]
    moving = _stall_update(cfg, stall, jnp.int32(20), ref.progress - 1.0, ref)
    assert int(moving.stall) == 14
    off = _stall_update(pl.PlannerConfig(stall_policy=False), jnp.int32(0), jnp.int32(0),
                         ref.progress, ref)
    assert int(off.stall) == 0 and not bool(off.restart) and float(off.relax) == 0.0


def test_line_of_sight_turn():
    """While stalled, a robot 1 m left of the line gets the heading correction atan2(-1, L)."""
    cfg = pl.PlannerConfig(los_lookahead=2.0)
    ref = _ref(cfg)
    pose = jnp.array([0.0, 1.0, 0.0], jnp.float32)
    turn = P.los_turn(cfg, pose, ref.s_ref, jnp.array(True), ref.remaining)
    assert float(turn) == pytest.approx(math.atan2(-1.0, 2.0), abs=1e-5)
    assert float(P.los_turn(cfg, pose, ref.s_ref, jnp.array(False), ref.remaining)) == 0.0


def test_detour_offset_picks_the_nearest_free_side(dune):
    """A wall across the route's left half: the route itself is blocked; the nearest free offset
    keeps detour_clearance from every point along the shifted reference."""
    cfg = pl.PlannerConfig()
    ref = _ref(cfg, progress=0.0)
    wall = jnp.asarray(np.stack([np.full(20, 3.0), np.linspace(-0.5, 3.0, 20)], 1), jnp.float32)
    valid = jnp.ones(20, bool)
    off, hold = _detour_offset(cfg, dune, ref, 0.0, 0.0, wall, valid, jnp.array(True))
    off = float(off)
    assert off < 0  # to the right, the free side
    shifted = np.asarray(P.shift_reference(ref.s_ref, off))
    assert min(_true_clearance(p, np.asarray(wall)) for p in shifted) >= cfg.detour_clearance - 1e-3
    assert float(hold) > 0
    # not stalled and past the hold: the route itself
    again, _ = _detour_offset(cfg, dune, ref, off, 0.0, wall, valid, jnp.array(False))
    assert float(again) == 0.0


def test_escape_candidates_and_the_stop_rule(dune):
    """In danger the escape keeps the NRMP action when it does not lose clearance, else the best
    candidate; the stop rule commands exactly [0, 0] below collision_threshold."""
    cfg = pl.PlannerConfig()
    T = cfg.receding
    pose = jnp.zeros(3, jnp.float32)
    wall = np.stack([np.full(30, 0.85), np.linspace(-2, 2, 30)], 1)  # 5 cm ahead of the front
    world = jnp.asarray(np.broadcast_to(wall, (T + 1, 30, 2)), jnp.float32)
    valid = jnp.ones((T + 1, 30), bool)
    u, s = jnp.zeros((T, 2), jnp.float32), jnp.zeros((T + 1, 3), jnp.float32)
    d0 = P.min_clearance(dune, pose[None], world[0], valid[0])[0]
    fwd = _escape(cfg, dune, pose, jnp.array([1.0, 0.0], jnp.float32), u, s, d0, world, valid,
                   jnp.array(False))
    assert bool(fwd.danger) and bool(fwd.escaped)
    assert float(fwd.action[0]) == pytest.approx(-cfg.escape_speed)  # backs away from the wall
    stop = _escape(pl.PlannerConfig(stop_policy="stop"), dune, pose,
                    jnp.array([1.0, 0.3], jnp.float32), u, s, d0, world, valid, jnp.array(False))
    np.testing.assert_array_equal(np.asarray(stop.action), [0.0, 0.0])
    assert bool(stop.stop) and bool(stop.danger)
    far = _escape(pl.PlannerConfig(stop_policy="stop"), dune, pose,
                   jnp.array([1.0, 0.3], jnp.float32), u, s, jnp.float32(2.0), world + 5.0, valid,
                   jnp.array(False))
    np.testing.assert_allclose(np.asarray(far.action), [1.0, 0.3])


def test_stall_break_starts_only_in_a_calm_scene():
    """At the stall cap for stall_break_time with nothing fast near: a break of
    stall_break_steps; a fast point within stall_break_radius prevents it."""
    cfg = pl.PlannerConfig(guard_horizon=10, stall_break_time=0.3, stall_break_steps=4)
    state = pl.PlannerState(*([None] * 12), stuck=jnp.int32(3), break_left=jnp.int32(0), reroute_prev=None)
    pts = jnp.array([[2.0, 0.0]], jnp.float32)
    calm = P.stall_break(cfg, state, jnp.int32(30), 30, jnp.zeros(3), pts, jnp.zeros((1, 2)),
                         jnp.ones(1, bool), jnp.array(False))
    assert bool(calm.breaking) and int(calm.break_left) == 3 and int(calm.stuck) == 0
    busy = P.stall_break(cfg, state, jnp.int32(30), 30, jnp.zeros(3), pts,
                         jnp.array([[1.0, 0.0]]), jnp.ones(1, bool), jnp.array(False))
    assert not bool(busy.breaking)


def test_guard_calm_reverse_rules(dune):
    """``guard_calm_reverse``: a plan driving into a wall ahead triggers the guard; the reference
    lies behind, so the candidate ending nearest it backs away at the grid's fastest reverse
    speed. In a calm scene with the step's reverse bound 0 (turned off the route) no candidate
    reverses; with reversing allowed (bound -0.3), with a mover near, or with the option off the
    fast escape stays. ``guard_calm_reverse_speed`` caps the reverse speed in a calm scene."""
    T, K = CFG.receding, 10
    base = dict(guard_horizon=K, guard_speeds=(-1.0, -0.6, 0.0, 0.5, 1.0, 2.0), guard_turns=7)
    wall = np.stack([np.full(31, 1.5), np.linspace(-1.5, 1.5, 31)], axis=1)
    world = jnp.asarray(np.broadcast_to(wall, (T + 1, 31, 2)), jnp.float32)
    valid = jnp.ones((T + 1, 31), bool)
    pose = jnp.zeros(3, jnp.float32)
    u = jnp.tile(jnp.array([[1.0, 0.0]], jnp.float32), (T, 1))
    s = rollout(pose, u, CFG.step_time).astype(jnp.float32)
    s_ref = jnp.stack([jnp.linspace(0.0, -1.5, T + 1), jnp.zeros(T + 1), jnp.zeros(T + 1)],
                      axis=1).astype(jnp.float32)
    clear0 = _true_clearance(np.zeros(3), wall)
    assert clear0 == pytest.approx(0.7, abs=1e-5)

    def guard(cfg, v_lo, calm):
        fn = jax.jit(P.guard, static_argnums=0)
        out = fn(cfg, dune, pose, u[0], u, s, jnp.float32(clear0), world, valid, s_ref,
                 jnp.zeros((cfg.guard_unseen_frames, 3), jnp.float32),
                 jnp.zeros((cfg.guard_unseen_frames,), bool), jnp.array(False), jnp.array(False),
                 jnp.float32(v_lo), None if calm is None else jnp.asarray(calm))
        assert bool(out.danger) and bool(out.escaped)
        return np.asarray(out.action)

    on = pl.PlannerConfig(**base, guard_calm_reverse=True)
    off = pl.PlannerConfig(**base)
    np.testing.assert_allclose(guard(off, -0.3, None), [-1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(guard(on, -0.3, False), [-1.0, 0.0], atol=1e-6)  # a mover near
    np.testing.assert_allclose(guard(on, -0.3, True), [-1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(guard(on, 0.0, False), [-1.0, 0.0], atol=1e-6)  # a mover near
    calm_off_route = guard(on, 0.0, True)
    assert calm_off_route[0] >= 0.0  # turned off the route and calm: no reversing at all
    np.testing.assert_allclose(guard(off, 0.0, True), [-1.0, 0.0], atol=1e-6)
    # guard_calm_reverse_speed: in a calm scene no candidate backs away faster than the cap
    capped = pl.PlannerConfig(**base, guard_calm_reverse_speed=0.6)
    np.testing.assert_allclose(guard(capped, -0.3, True), [-0.6, 0.0], atol=1e-6)
    np.testing.assert_allclose(guard(capped, -0.3, False), [-1.0, 0.0], atol=1e-6)
    with pytest.raises(ValueError, match="guard_calm_reverse_speed"):
        pl.PlannerConfig(**base, guard_calm_reverse_speed=-0.1)
    with pytest.raises(ValueError, match="calm"):
        guard(on, -0.3, None)


def test_stall_break_rank(dune):
    """During a break the guard executes a safe candidate that moves, reversing no faster than
    ``v_lo``: with ``stall_break_rank="clearance"`` the one with the largest look-ahead score,
    with ``"reference"`` the one ending nearest the reference at step K (brute force over the
    candidate grid); ``stall_break_clearance`` raises the score they must keep. A wall ahead, the
    reference off to the left."""
    T, K = CFG.receding, 10
    base = dict(guard_horizon=K, guard_speeds=(-1.0, -0.6, 0.0, 0.5, 1.0, 2.0), guard_turns=7,
                stall_break_time=2.0)
    wall = np.stack([np.full(31, 1.5), np.linspace(-1.5, 1.5, 31)], axis=1)
    world = jnp.asarray(np.broadcast_to(wall, (T + 1, 31, 2)), jnp.float32)
    valid = jnp.ones((T + 1, 31), bool)
    pose = jnp.zeros(3, jnp.float32)
    u = jnp.zeros((T, 2), jnp.float32)
    s = rollout(pose, u, CFG.step_time).astype(jnp.float32)
    s_ref = jnp.stack([jnp.zeros(T + 1), jnp.linspace(0.0, 2.0, T + 1), jnp.full(T + 1, 1.5)],
                      axis=1).astype(jnp.float32)
    v_lo = -0.3

    def pick(rank, keep=None):
        cfg = pl.PlannerConfig(**base, stall_break_rank=rank, stall_break_clearance=keep)
        out = jax.jit(P.guard, static_argnums=0)(
            cfg, dune, pose, u[0], u, s, jnp.float32(0.7), world, valid, s_ref,
            jnp.zeros((cfg.guard_unseen_frames, 3), jnp.float32),
            jnp.zeros((cfg.guard_unseen_frames,), bool), jnp.array(True), jnp.array(False),
            jnp.float32(v_lo))
        assert bool(out.danger) and bool(out.escaped) and not bool(out.stop)
        return cfg, np.asarray(out.action)

    cfg, by_clear = pick("clearance")
    _, by_ref = pick("reference")
    cands = np.asarray(P.guard_controls(cfg, jnp.float32))
    trajs = jax.vmap(rollout, in_axes=(None, 0, None))(
        pose, jnp.broadcast_to(jnp.asarray(cands)[:, None], (len(cands), T, 2)), cfg.step_time)
    clear = np.asarray(_lookahead_clearance(cfg, dune, trajs, world, valid))
    gap = np.linalg.norm(np.asarray(trajs)[:, K, :2] - np.asarray(s_ref)[K, :2], axis=-1)
    ok = (cands[:, 0] != 0.0) & (cands[:, 0] >= v_lo) & (clear >= cfg.guard_threshold)
    assert ok.sum() >= 3
    np.testing.assert_allclose(by_clear, cands[np.argmax(np.where(ok, clear, -np.inf))], atol=1e-6)
    np.testing.assert_allclose(by_ref, cands[np.argmin(np.where(ok, gap, np.inf))], atol=1e-6)
    end = lambda a: np.asarray(trajs)[np.flatnonzero(np.all(cands == a, axis=1))[0], K]  # noqa: E731
    assert not np.allclose(by_ref, by_clear) and end(by_ref)[1] > end(by_clear)[1] + 0.05  # to the left
    # stall_break_clearance: only candidates keeping that score are eligible
    keep = float(np.median(clear[ok]))
    _, by_ref_keep = pick("reference", keep)
    ok_keep = ok & (clear >= keep)
    np.testing.assert_allclose(by_ref_keep, cands[np.argmin(np.where(ok_keep, gap, np.inf))], atol=1e-6)
    with pytest.raises(ValueError, match="stall_break_rank"):
        pl.PlannerConfig(**base, stall_break_rank="nearest")
    with pytest.raises(ValueError, match="stall_break_clearance"):
        pl.PlannerConfig(**base, stall_break_clearance=-0.1)


def test_is_calm_means_no_fast_point_near():
    cfg = pl.PlannerConfig(stall_break_radius=5.0, stall_break_static_speed=0.3)
    pts = jnp.array([[2.0, 0.0], [8.0, 0.0]])
    calm = lambda vel, valid: bool(P.is_calm(cfg, jnp.zeros(3), pts, jnp.asarray(vel), valid))
    assert calm([[0.2, 0.0], [2.0, 0.0]], jnp.array([True, True]))  # the fast one is far
    assert not calm([[0.4, 0.0], [0.0, 0.0]], jnp.array([True, True]))
    assert calm([[0.4, 0.0], [0.0, 0.0]], jnp.array([False, True]))  # padding does not count
