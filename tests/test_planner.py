"""Planner: closed-loop tracking and avoidance on the unicycle, boundary errors, jit/vmap behaviour.

Closed loops integrate the exact unicycle (forward Euler, numpy) with the planner's action and
measure the true clearance with the exact point-to-polygon distance.
"""

import dataclasses
import math
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

from mfneupan_jax import planner as pl
from mfneupan_jax.config import ConfigError
from mfneupan_jax.dune import load_dune
from mfneupan_jax.robot import make_robot, point_polygon_distance

CFG = pl.PlannerConfig()
ROBOT = make_robot(length=1.6, width=2.0)
CONFIGS = pathlib.Path(__file__).resolve().parents[1] / "configs" / "planner"


@pytest.fixture(scope="module")
def dune():
    return load_dune()[0]


@pytest.fixture(scope="module")
def params(dune):
    return pl.PlannerParams(pl.PlannerWeights(), dune)


def _padded(points, valid=None, velocities=None, step_index=None):
    """The padded arguments that :class:`Planner` passes (same jit signature: one compile)."""
    n, m = len(points), CFG.max_input_points
    P = np.zeros((m, 2), np.float32)
    V = np.zeros((m, 2), np.float32)
    S = np.full((m,), -1, np.int32)
    M = np.zeros((m,), bool)
    P[:n] = points
    M[:n] = True if valid is None else valid
    if velocities is not None:
        V[:n] = velocities
    if step_index is not None:
        S[:n] = step_index
    return P, M, V, np.ones((m,), np.float32), S


def _euler(pose, action, dt=0.1):
    x, y, th = pose
    v, w = action
    return np.array([x + dt * v * math.cos(th), y + dt * v * math.sin(th), th + dt * w])


def _true_clearance(pose, points):
    c, s = math.cos(pose[2]), math.sin(pose[2])
    R = np.array([[c, -s], [s, c]])
    local = (np.asarray(points) - pose[:2]) @ R  # R^T (o - p) row-wise
    return float(np.min(point_polygon_distance(local, ROBOT.vertex_array)))


def _closed_loop(planner, pose, points=None, steps=200):
    pose = np.asarray(pose, np.float64)
    actions, clearances = [], []
    out = None
    for _ in range(steps):
        out = planner.step(pose, points)
        if bool(out.arrived):
            break
        a = np.asarray(out.action, np.float64)
        assert np.all(np.isfinite(a))
        actions.append(a)
        pose = _euler(pose, a)
        if points is not None:
            clearances.append(_true_clearance(pose, points))
    return pose, out, np.array(actions), np.array(clearances)


def test_pure_tracking_reaches_route_end(dune):
    planner = pl.Planner(dune=dune)
    planner.set_path([[6.0, 0.0, 0.0]], pose=[0.0, 0.0, 0.0])
    pose, out, actions, _ = _closed_loop(planner, [0.0, 0.0, 0.0], None, steps=150)
    assert bool(out.arrived) and bool(out.stopped)
    assert np.hypot(pose[0] - 6.0, pose[1]) <= CFG.arrive_threshold
    assert np.max(actions[:, 0]) <= CFG.max_speed[0] + 1e-4
    np.testing.assert_array_equal(np.asarray(out.action), 0.0)
    assert np.isinf(float(out.min_distance))


def test_lateral_offset_final_approach_converges(dune):
    """The reference parks 0.2-0.8 m next to the goal; ours must reach the 0.1 m threshold."""
    planner = pl.Planner(dune=dune)
    planner.set_path([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
    planner.reset([3.5, 0.6, 0.0])
    pose, out, _, _ = _closed_loop(planner, [3.5, 0.6, 0.0], None, steps=250)
    assert bool(out.arrived), pose
    assert np.hypot(pose[0] - 5.0, pose[1]) <= CFG.arrive_threshold


def test_final_approach_in_reverse_reaches_an_end_behind(dune):
    """The route end 0.6 m behind the robot: it backs onto it. With a forward speed reference
    (before the fix in path.reference) it crept away from the end and parked."""
    planner = pl.Planner(dune=dune)
    planner.set_path([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    planner.reset([1.4, 0.1, math.pi])
    pose, out, actions, _ = _closed_loop(planner, [1.4, 0.1, math.pi], None, steps=100)
    assert bool(out.arrived), pose
    assert np.hypot(pose[0] - 2.0, pose[1]) <= CFG.arrive_threshold
    assert np.min(actions[:, 0]) >= -CFG.max_reverse_speed - 1e-5
    assert np.mean(actions[:, 0] < 0) > 0.5  # it reversed, rather than turning round


def test_obstacle_on_route_is_avoided(dune):
    # A round obstacle (radius 1 m) inside the corridor the 2 m wide robot sweeps along the route,
    # centred 1.2 m off the line. Known limitation (the reference's failure 4): an obstacle that
    # lies entirely within the span of the robot's flat front (|y| < 1 m) is a local minimum, the
    # NRMP obstacle rows (lambda fixed, position only) then push the robot straight back and it
    # parks at d_max in front of it.
    ang = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    obstacle = np.stack([7.0 + np.cos(ang), 1.2 + np.sin(ang)], axis=1)
    planner = pl.Planner(dune=dune)
    planner.set_path([[14.0, 0.0, 0.0]], pose=[0.0, 0.0, 0.0])
    pose, out, _, clear = _closed_loop(planner, [0.0, 0.0, 0.0], obstacle, steps=300)
    assert bool(out.arrived), pose
    assert clear.min() > 0.0
    assert np.hypot(pose[0] - 14.0, pose[1]) <= CFG.arrive_threshold


def test_centred_obstacle_no_local_minimum(dune):
    """With the heading sensitivity in the obstacle rows, a centred obstacle is passed too."""
    ang = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    obstacle = np.stack([7.0 + 0.5 * np.cos(ang), 0.5 * np.sin(ang)], axis=1)
    planner = pl.Planner(dune=dune)
    planner.set_path([[14.0, 0.0, 0.0]], pose=[0.0, 0.0, 0.0])
    pose, out, _, clear = _closed_loop(planner, [0.0, 0.0, 0.0], obstacle, steps=300)
    assert bool(out.arrived), pose
    assert clear.min() > 0.0


def test_reverse_speed_limit(dune):
    # The goal lies behind the robot and a wall is right in front of it.
    wall = np.stack([np.full(30, 1.2), np.linspace(-3, 3, 30)], axis=1)
    planner = pl.Planner(dune=dune)
    planner.set_path([[0.0, 0.0, 0.0], [-4.0, 0.0, 0.0]])
    planner.reset([0.0, 0.0, 0.0])
    _, _, actions, clear = _closed_loop(planner, [0.0, 0.0, 0.0], wall, steps=60)
    assert actions[:, 0].min() >= -CFG.max_reverse_speed - 1e-6
    assert actions[:, 0].min() < -0.5 * CFG.max_reverse_speed  # it does reverse here
    assert clear.min() > 0.0


def test_reverse_heading_limit_turns_instead_of_backing_along_the_route(dune):
    """Facing away from the route with a wall ahead, the default backs along the route (blind:
    the lidar sees the front); with ``reverse_heading_limit`` it does not reverse while the
    heading is more than the limit off the route's, turns round and arrives."""
    route = [[0.0, 0.0, 0.0], [8.0, 0.0, 0.0]]
    start = [0.0, 0.0, math.pi]
    wall = np.stack([np.full(30, -1.6), np.linspace(-3, 3, 30)], axis=1)
    free = pl.Planner(dune=dune)
    free.set_path(route, pose=start)
    _, _, back, _ = _closed_loop(free, start, wall, steps=10)
    assert np.min(back[:, 0]) < -0.5 * CFG.max_reverse_speed
    limit = math.pi / 3
    planner = pl.Planner(dataclasses.replace(CFG, reverse_heading_limit=limit), dune=dune)
    planner.set_path(route, pose=start)
    pose, headings, actions = np.asarray(start, np.float64), [], []
    for _ in range(150):
        out = planner.step(pose, wall)
        if bool(out.arrived):
            break
        headings.append(pose[2])
        actions.append(np.asarray(out.action, np.float64))
        pose = _euler(pose, actions[-1])
        assert _true_clearance(pose, wall) > 0.0
    assert bool(out.arrived), pose
    actions = np.array(actions)
    err = np.abs(np.angle(np.exp(1j * np.array(headings))))
    assert np.all(actions[err > limit + 1e-6, 0] >= -1e-6)
    assert np.any(err > limit + 1e-6)  # it did face away at first
    with pytest.raises(ValueError, match="reverse_heading_limit"):
        pl.PlannerConfig(reverse_heading_limit=4.0)


def test_escape_instead_of_freezing(dune):
    """Clearance below collision_threshold: keep moving to a larger clearance, no frozen zero."""
    wall = np.stack([np.full(40, 0.85), np.linspace(-3, 3, 40)], axis=1)  # 5 cm in front
    planner = pl.Planner(dune=dune)
    planner.set_path([[10.0, 0.0, 0.0]], pose=[0.0, 0.0, 0.0])
    pose = np.zeros(3)
    c0 = _true_clearance(pose, wall)
    out = planner.step(pose, wall)
    assert bool(out.stats.danger) and not bool(out.stopped)
    assert np.any(np.abs(np.asarray(out.action)) > 1e-3)
    assert abs(float(out.action[0])) <= CFG.escape_speed + 1e-6
    pose = _euler(pose, np.asarray(out.action, np.float64))
    assert _true_clearance(pose, wall) >= c0 - 1e-3
    for _ in range(10):
        out = planner.step(pose, wall)
        pose = _euler(pose, np.asarray(out.action, np.float64))
    assert _true_clearance(pose, wall) > CFG.collision_threshold


def test_boundary_errors(dune):
    planner = pl.Planner(dune=dune)
    with pytest.raises(ValueError, match="set_path"):
        planner.step([0, 0, 0], None)
    planner.set_path([[5.0, 0.0, 0.0]], pose=[0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="NaN"):
        planner.step([0.0, np.nan, 0.0], None)
    with pytest.raises(ValueError, match="pose"):
        planner.step([0.0, 0.0], None)
    with pytest.raises(ValueError, match=r"points must have shape \(N, 2\)"):
        planner.step([0, 0, 0], np.zeros((4, 3)))
    with pytest.raises(ValueError, match="velocities"):
        planner.step([0, 0, 0], np.zeros((4, 2)), velocities=np.zeros((3, 2)))
    with pytest.raises(ValueError, match="step_index"):
        planner.step([0, 0, 0], np.zeros((2, 2)) + 5, step_index=[0, 11])
    with pytest.raises(ValueError, match="NaN"):
        planner.set_path([[np.nan, 0.0, 0.0]])
    with pytest.raises(ValueError, match="another robot"):
        pl.Planner(robot=make_robot(length=1.0, width=1.0), dune=dune)
    # NaN points are dropped at the boundary: same result as without them.
    pts = np.array([[4.0, 1.5], [np.nan, 1.0], [3.0, np.inf]])
    planner.reset([0.0, 0.0, 0.0])
    a = planner.step([0, 0, 0], pts)
    planner.reset([0.0, 0.0, 0.0])
    b = planner.step([0, 0, 0], pts[:1])
    np.testing.assert_allclose(np.asarray(a.action), np.asarray(b.action), atol=1e-6)


def test_nan_points_inside_jit_are_masked(params):
    path = pl.make_path(CFG, [[0, 0, 0], [10, 0, 0]])
    state = pl.init_state(CFG, path, jnp.zeros(3))
    rng = np.random.default_rng(0)
    pts = rng.uniform(-6, 6, (64, 2)).astype(np.float32)
    pts[np.hypot(pts[:, 0], pts[:, 1]) < 1.6] += 3.0
    bad = pts.copy()
    bad[::7] = np.nan
    bad[3, 1] = np.inf
    vel = np.zeros((64, 2), np.float32)
    vel[5] = np.nan
    ref_valid = np.all(np.isfinite(bad), axis=1)
    ref_valid[5] = False
    pose = jnp.zeros(3)
    out = pl.step_jit(params, CFG, state, pose, *_padded(bad, velocities=vel))
    clean = np.where(ref_valid[:, None], bad, 0.0)
    ref = pl.step_jit(params, CFG, state, pose, *_padded(clean, valid=ref_valid))
    for leaf in jax.tree.leaves((out.action, out.opt_controls, out.min_distance, out.stats.nrmp)):
        assert np.all(np.isfinite(np.asarray(leaf)))
    np.testing.assert_allclose(np.asarray(out.action), np.asarray(ref.action), atol=1e-5)
    assert int(out.stats.num_points) == int(ref_valid.sum())


def test_no_recompile_when_point_count_changes(dune):
    planner = pl.Planner(dune=dune)
    planner.set_path([[5.0, 0.0, 0.0]], pose=[0.0, 0.0, 0.0])
    planner.step([0, 0, 0], np.array([[3.0, 2.0]]))
    size = pl._step_flat_jit._cache_size()
    rng = np.random.default_rng(1)
    for n in (0, 7, 150, 700):
        planner.step([0.1, 0, 0], rng.uniform(2, 8, (n, 2)))
    # optional inputs given or left out: the same compiled step
    planner.step([0.1, 0, 0], [[3.0, 2.0]], velocities=[[0.5, 0.0]], point_weights=[2.0],
                 step_index=[-1])
    planner.step([0.1, 0, 0], [[3.0, 2.0]], velocities=[[0.5, 0.0]])
    assert pl._step_flat_jit._cache_size() == size


def test_downsampling_and_step_index(params):
    path = pl.make_path(CFG, [[0, 0, 0], [10, 0, 0]])
    state = pl.init_state(CFG, path, jnp.zeros(3))
    pts = np.random.default_rng(2).uniform(3, 9, (300, 2))
    out = pl.step_jit(params, CFG, state, jnp.zeros(3), *_padded(pts))
    assert int(out.stats.num_points) == 300
    assert int(out.stats.num_dune_points) == CFG.dune_max_num
    # Only time-indexed (predicted) points: no clearance at the current pose, still a plan.
    out = pl.step_jit(params, CFG, state, jnp.zeros(3), *_padded(pts, step_index=5))
    assert np.isinf(float(out.min_distance))
    assert np.all(np.isfinite(np.asarray(out.action)))


def _wall_and_clutter(n_far=99_950, seed=0):
    """A 50-point wall 2 m ahead of a robot at the origin, then far clutter 30-40 m away."""
    wall = np.stack([np.full(50, 2.0), np.linspace(-2.5, 2.5, 50)], 1)
    rng = np.random.default_rng(seed)
    r, a = rng.uniform(30, 40, n_far), rng.uniform(-np.pi, np.pi, n_far)
    far = np.stack([r * np.cos(a), r * np.sin(a)], 1)
    return wall, far


def test_overflow_keeps_the_nearest_points(dune):
    """Beyond max_input_points the nearest points are kept: a near wall hidden among 99,950 far
    points gives the action of the wall alone (a uniform stride kept one wall point at most)."""
    wall, far = _wall_and_clutter()
    actions = []
    for pts in (wall, np.concatenate([far[:50_000], wall, far[50_000:]])):
        planner = pl.Planner(dune=dune)
        planner.set_path([[10.0, 0.0, 0.0]], pose=[0.0, 0.0, 0.0])
        out = planner.step([0.0, 0.0, 0.0], pts)
        actions.append(np.asarray(out.action))
    assert int(out.stats.num_points) == CFG.max_input_points
    assert planner.n_dropped_total == len(far) + len(wall) - CFG.max_input_points
    np.testing.assert_allclose(actions[1], actions[0], atol=1e-5)
    assert actions[0][0] < 0.5  # the wall slows it down (no free run at the wall)


def test_dune_downsampling_keeps_the_nearest(params):
    """Inside the step, more valid points than dune_max_num: DUNE gets the nearest ones."""
    wall, far = _wall_and_clutter(n_far=CFG.max_input_points - 50, seed=1)
    pts = np.concatenate([far, wall])  # the wall last in input order
    idx, keep = pl._downsample(jnp.ones(len(pts), bool), CFG.dune_max_num,
                               jnp.asarray(np.sum(pts**2, axis=1)))
    idx = np.asarray(idx)[np.asarray(keep)]
    near = np.argsort(np.sum(pts**2, axis=1))[: CFG.dune_max_num]
    assert set(idx.tolist()) == set(near.tolist()) and np.all(np.diff(idx) > 0)
    assert set(range(len(far), len(pts))) <= set(idx.tolist())
    # no more valid points than slots: all of them, in input order, padding after
    valid = np.zeros(len(pts), bool)
    valid[::7] = True
    idx, keep = pl._downsample(jnp.asarray(valid), CFG.dune_max_num, jnp.zeros(len(pts)))
    n = int(valid.sum())
    np.testing.assert_array_equal(np.asarray(idx)[:n], np.flatnonzero(valid))
    assert np.asarray(keep)[:n].all() and not np.asarray(keep)[n:].any()


def test_reference_stop_rule_and_no_stall_policy(dune):
    """planner=neupan_ref's rules: exactly [0, 0] while the clearance is below
    collision_threshold (the escape policy moves instead); no stall counter without the policy."""
    wall = np.stack([np.full(40, 0.85), np.linspace(-2, 2, 40)], 1)  # 5 cm off the front edge
    acts = {}
    for policy in ("stop", "escape"):
        planner = pl.Planner(pl.PlannerConfig(stop_policy=policy, stall_policy=policy == "escape"),
                             dune=dune)
        planner.set_path([[10.0, 0.0, 0.0]], pose=[0.0, 0.0, 0.0])
        outs = [planner.step([0.0, 0.0, 0.0], wall) for _ in range(15)]
        acts[policy] = np.asarray(outs[-1].action)
        assert bool(outs[-1].stats.danger)
    np.testing.assert_array_equal(acts["stop"], [0.0, 0.0])
    assert bool(outs[-1].stopped) is False and np.any(acts["escape"] != 0.0)
    assert int(outs[-1].stats.stall) > 0  # the escape planner (stall policy on) counts the stall
    planner = pl.Planner(pl.PlannerConfig(stop_policy="stop", stall_policy=False), dune=dune)
    planner.set_path([[10.0, 0.0, 0.0]], pose=[0.0, 0.0, 0.0])
    for _ in range(15):
        out = planner.step([0.0, 0.0, 0.0], wall)
    assert int(out.stats.stall) == 0 and bool(out.stopped)
    with pytest.raises(ValueError, match="stop_policy"):
        pl.PlannerConfig(stop_policy="freeze")


def test_dune_candidates_give_the_full_batch_result(params):
    """DUNE on the ``dune_candidate_factor * K`` nearest points per step (by exact clearance)
    plans like DUNE on all ``N_d`` points (the default): same selection, same NRMP problems."""
    assert CFG.dune_candidate_factor == 0
    cand = pl.PlannerConfig(dune_candidate_factor=2)
    full = CFG
    path = pl.make_path(CFG, [[0, 0, 0], [12, 0, 0]])
    rng = np.random.default_rng(11)
    for trial in range(4):
        pose = jnp.asarray([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3)])
        state = pl.init_state(CFG, path, pose)._replace(
            u_bar=jnp.tile(jnp.asarray([[2.0, 0.0]]), (CFG.receding, 1))
        )
        pts = np.concatenate([rng.uniform([2, -4], [9, 4], (150, 2)),
                              rng.normal([4.0, 0.3], 0.4, (40, 2))]).astype(np.float32)
        pts = pts[np.hypot(pts[:, 0] - pose[0], pts[:, 1] - pose[1]) > 1.8]
        args = (pose,) + _padded(pts)
        a = pl.step_jit(params, cand, state, *args)
        b = pl.step_jit(params, full, state, *args)
        assert int(a.stats.pan_iterations) == int(b.stats.pan_iterations), trial
        np.testing.assert_allclose(float(a.min_distance), float(b.min_distance), atol=1e-5)
        np.testing.assert_allclose(np.asarray(a.opt_controls), np.asarray(b.opt_controls), atol=2e-3)
        np.testing.assert_allclose(np.asarray(a.action), np.asarray(b.action), atol=1e-3)


def test_vmap_over_a_batch_of_states(params):
    path = pl.make_path(CFG, [[0, 0, 0], [10, 0, 0]])
    poses = jnp.stack([jnp.array([0.2 * i, 0.1 * (i - 4), 0.05 * i]) for i in range(8)])
    states = jax.jit(jax.vmap(lambda p: pl.init_state(CFG, path, p)))(poses)
    # the padded inputs of the other tests: the unbatched step below is their compiled program
    args = _padded(np.asarray([[5.0, 0.5], [6.0, -1.0], [4.0, 2.0]]))
    batched = jax.jit(jax.vmap(lambda s, p: pl.step(params, CFG, s, p, *args)))(states, poses)
    assert batched.action.shape == (8, 2)
    assert batched.opt_states.shape == (8, CFG.receding + 1, 3)
    one = pl.step_jit(params, CFG, jax.tree.map(lambda x: x[3], states), poses[3], *args)
    np.testing.assert_allclose(np.asarray(batched.action[3]), np.asarray(one.action), atol=1e-3)
    assert np.all(np.isfinite(np.asarray(batched.action)))


@pytest.mark.slow  # two float64 compilations of the planner step
def test_vmap_equals_single_steps_in_float64(params):
    """In float64 the batched step is the unbatched one to 1e-5 per element (about 1e-12 here):
    the float32 differences above (up to a few 1e-3 m/s at some elements) are the rounding of
    batched matmuls, amplified by NRMP's weakly curved directions, not a batching error."""
    with jax.enable_x64(True):
        f64 = lambda tree: jax.tree.map(  # noqa: E731
            lambda x: jnp.asarray(x, jnp.float64) if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating) else x, tree)
        p64 = f64(params)
        path = f64(pl.make_path(CFG, [[0, 0, 0], [10, 0, 0]]))
        poses = jnp.asarray([[0.2 * i, 0.1 * (i - 8), 0.05 * i] for i in range(16)], jnp.float64)
        states = jax.vmap(lambda p: pl.init_state(CFG, path, p))(poses)
        pts = np.random.default_rng(0).uniform([2, -3], [7, 3], (60, 2))
        P, M, V, W, S = _padded(pts)
        args = (jnp.asarray(P, jnp.float64), jnp.asarray(M), jnp.asarray(V, jnp.float64),
                jnp.asarray(W, jnp.float64), jnp.asarray(S))
        step = lambda s, p: pl.step(p64, CFG, s, p, *args)  # noqa: E731
        batched = jax.jit(jax.vmap(step))(states, poses)
        single = jax.jit(step)
        assert batched.action.dtype == jnp.float64
        for i in range(16):
            one = single(jax.tree.map(lambda x: x[i], states), poses[i])
            np.testing.assert_allclose(np.asarray(batched.action[i]), np.asarray(one.action), atol=1e-5, rtol=0)


def test_planner_config_group_and_strict_keys(dune, tmp_path):
    raw = yaml.safe_load((CONFIGS / "neupan.yaml").read_text())
    robot = yaml.safe_load((CONFIGS.parent / "robot" / "diff.yaml").read_text())
    planner = pl.Planner.from_dict(raw, robot)
    assert planner.cfg == pl.PlannerConfig()
    assert planner.params.weights == pl.PlannerWeights()
    with pytest.raises(ConfigError, match="recedng"):
        pl.Planner.from_dict({"recedng": 10})
    with pytest.raises(ConfigError, match="etaa"):
        pl.Planner.from_dict({"weights": {"etaa": 1.0}})
    with pytest.raises(FileNotFoundError, match="train_dune"):
        pl.Planner.from_dict({}, checkpoint=tmp_path / "missing")


def _segment(a, b, spacing=0.1):
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = max(2, int(np.ceil(np.linalg.norm(b - a) / spacing)) + 1)
    return a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)


def test_blocked_route_gap_detour_no_freeze(dune):
    """The route runs into a baffle; the only way on is a 3 m gap beside it (the reference's
    corridor). d_max = 1 m holds the 2 m wide robot in front of the gap (0.5 m each side) and the
    route itself is blocked: without the stall policy and the detour it parks there for good.
    (The 475 points exceed dune_max_num = 100: DUNE gets the 100 nearest. With the earlier
    uniform stride in input order this failed: the robot crept to stall_d_max in front of the
    baffle, then turning cost clearance.)"""
    baffle = np.concatenate([_segment([6.0, -4.0], [6.0, 1.0]), _segment([7.0, -4.0], [7.0, 1.0]),
                             _segment([6.0, 1.0], [7.0, 1.0])])
    walls = np.concatenate([_segment([-2.0, 4.0], [16.0, 4.0]), _segment([-2.0, -4.0], [16.0, -4.0])])
    points = np.concatenate([baffle, walls])
    planner = pl.Planner(dune=dune)
    planner.set_path([[14.0, 0.0, 0.0]], pose=[0.0, 0.0, 0.0])
    pose, out, actions, clear = _closed_loop(planner, [0.0, 0.0, 0.0], points, steps=500)
    assert bool(out.arrived), pose
    assert clear.min() > 0.0
    assert np.hypot(pose[0] - 14.0, pose[1]) <= CFG.arrive_threshold


def test_fully_blocked_route_relaxes_margin_but_stays_clear(dune):
    """A wall across the whole route: the stall policy relaxes d_max (and restarts PAN), the robot
    keeps planning (never a latched stop) and never touches the wall."""
    wall = _segment([5.0, -8.0], [5.0, 8.0])
    planner = pl.Planner(dune=dune)
    planner.set_path([[10.0, 0.0, 0.0]], pose=[0.0, 0.0, 0.0])
    pose = np.zeros(3)
    d_max_used, restarts = [], 0
    for _ in range(120):
        out = planner.step(pose, wall)
        d_max_used.append(float(out.stats.d_max))
        restarts += int(out.stats.restart)
        pose = _euler(pose, np.asarray(out.action, np.float64))
        assert _true_clearance(pose, wall) > 0.0
    assert d_max_used[0] == pytest.approx(1.0)
    assert min(d_max_used) == pytest.approx(CFG.stall_d_max, abs=1e-5)
    assert restarts >= 2
    assert int(out.stats.stall) > 0


_GUARD = dict(guard_horizon=10, guard_speeds=(-1.0, -0.6, 0.0, 0.5, 1.0, 2.0), guard_turns=7)


def _baffle_run(dune, cfg, mover=None, steps=800):
    """The baffle of the test above on a longer route (end at x = 20 m). ``mover``: optional
    ``(points, velocity)`` handed to the planner as moving points (not integrated: only what
    the planner is told matters). Returns (arrived, pose, true clearances, actions, breaks)."""
    # (a 2.5 m gap beside the baffle for the 2 m wide robot; with the 3 m gap of the test above
    # the guard alone finds the way)
    baffle = np.concatenate([_segment([6.0, -4.0], [6.0, 1.5]), _segment([7.0, -4.0], [7.0, 1.5]),
                             _segment([6.0, 1.5], [7.0, 1.5])])
    walls = np.concatenate([_segment([-2.0, 4.0], [22.0, 4.0]),
                            _segment([-2.0, -4.0], [22.0, -4.0])])
    static = points = np.concatenate([baffle, walls])
    vel = np.zeros_like(points)
    if mover is not None:
        points = np.concatenate([points, mover[0]])
        vel = np.concatenate([vel, np.tile(mover[1], (len(mover[0]), 1))])
    planner = pl.Planner(cfg=cfg, dune=dune)
    planner.set_path([[20.0, 0.0, 0.0]], pose=[0.0, 0.0, 0.0])
    pose, clear, actions, breaks = np.zeros(3), [], [], []
    out = None
    for _ in range(steps):
        out = planner.step(pose, points, velocities=vel)
        if bool(out.arrived):
            break
        a = np.asarray(out.action, np.float64)
        actions.append(a)
        breaks.append(bool(out.stats.stall_break))
        pose = _euler(pose, a)
        clear.append(_true_clearance(pose, static))
    return bool(out.arrived), pose, np.array(clear), np.array(actions), np.array(breaks)


def test_stall_break_leaves_a_static_deadlock(dune):
    """With the guard on, the robot parks in front of the baffle for good: NRMP will not turn
    (every move loses clearance below the relaxed d_max) and the guard's safe candidate nearest
    the reference is standing still. The stall break takes standing still out of the guard's
    choice after 2 s at the stall cap: the robot backs off and turns, repeatedly, without touching
    anything. (Here that does not get it through the 2.5 m gap: a known limitation, see
    docs/limitations.md. The deadlock itself, without the break: the slow test below.)"""
    cfg = pl.PlannerConfig(**_GUARD, stall_break_time=2.0)
    arrived, pose, clear, actions, breaks = _baffle_run(dune, cfg, steps=400)
    assert clear.min() > 0.0
    assert breaks.sum() >= 3 * cfg.stall_break_steps  # repeated breaks
    assert np.abs(actions[~breaks][-50:]).max() > 1e-3 or breaks[-50:].any()  # not parked
    # during a break the robot moves, and never reverses faster than NRMP may
    assert np.all(actions[breaks, 0] != 0.0)
    assert actions[breaks, 0].min() >= -cfg.max_reverse_speed - 1e-6


@pytest.mark.slow
def test_without_the_stall_break_the_guard_parks_at_the_baffle(dune):
    """The deadlock the stall break exists for: the guard alone parks in front of the baffle."""
    arrived, pose, clear, actions, breaks = _baffle_run(dune, pl.PlannerConfig(**_GUARD), steps=400)
    assert not arrived and pose[0] < 6.0 and not breaks.any()


def test_stall_break_waits_while_a_mover_is_near(dune):
    """A point moving at 0.5 m/s within stall_break_radius of the parked robot: no break (backing
    away blind is how movers hit the robot); with a radius that excludes it, the break runs."""
    disc = np.array([3.0, -2.5]) + 0.3 * np.stack(
        [np.cos(np.linspace(0, 2 * np.pi, 12, endpoint=False)),
         np.sin(np.linspace(0, 2 * np.pi, 12, endpoint=False))], 1)
    cfg = pl.PlannerConfig(**_GUARD, stall_break_time=2.0)
    assert cfg.stall_break_radius == 5.0
    _, pose, _, _, breaks = _baffle_run(dune, cfg, (disc, np.array([0.0, 0.5])), steps=150)
    assert not breaks.any() and pose[0] < 6.0
    # the same mover 7 m further back, beyond the radius of the parked robot: the break runs
    # (the same config: one compiled planner for these tests)
    _, _, _, _, breaks = _baffle_run(dune, cfg, (disc - [7.0, 0.0], np.array([0.0, 0.5])), steps=150)
    assert breaks.any()


def test_stall_break_config_errors():
    with pytest.raises(ValueError, match="guard_horizon"):
        pl.PlannerConfig(stall_break_time=2.0)
    with pytest.raises(ValueError, match="stall_break_steps"):
        pl.PlannerConfig(**_GUARD, stall_break_time=2.0, stall_break_steps=0)


def test_speed_limit_ref_speed_margin(dune):
    """The planned and executed speed stay below ref_speed + ref_speed_margin (the -eta d reward
    alone made the robot race past movers at 6.7 m/s with ref_speed 4)."""
    assert CFG.speed_limit == pytest.approx(CFG.ref_speed + CFG.ref_speed_margin)
    assert CFG.nrmp_config.u_max[0] == pytest.approx(CFG.speed_limit)
    assert pl.PlannerConfig(ref_speed_margin=None).speed_limit == CFG.max_speed[0]
    # An obstacle close beside the route: speeding up would gain clearance-time but is capped.
    ang = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    obstacle = np.stack([8.0 + np.cos(ang), 2.3 + np.sin(ang)], axis=1)
    planner = pl.Planner(dune=dune)
    planner.set_path([[16.0, 0.0, 0.0]], pose=[0.0, 0.0, 0.0])
    pose, out, actions, clear = _closed_loop(planner, [0.0, 0.0, 0.0], obstacle, steps=200)
    assert bool(out.arrived)
    assert actions[:, 0].max() <= CFG.speed_limit + 1e-5
    assert clear.min() > 0.0


# ---------------------------------------------------------------------------------- guard


def _corridor_run(dune, cfg, mover_speed, steps=80):
    """A 3.2 m corridor (the robot is 2 m wide) and a disc (radius 0.5 m) coming head-on along it;
    true point velocities are given. Returns the minimum true clearance to the disc and walls."""
    xs = np.arange(-15.0, 30.0, 0.25)
    walls = np.concatenate([np.stack([xs, np.full_like(xs, s)], 1) for s in (1.6, -1.6)])
    ang = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    disc = 0.5 * np.stack([np.cos(ang), np.sin(ang)], 1)
    c, v = np.array([6.0, 0.0]), np.array([-mover_speed, 0.0])
    planner = pl.Planner(cfg=cfg, dune=dune)
    planner.set_path([[30.0, 0.0, 0.0]], pose=[0.0, 0.0, 0.0])
    pose, min_mover, min_walls, guarded = np.zeros(3), np.inf, np.inf, 0
    for _ in range(steps):
        pts = np.concatenate([walls, disc + c])
        vel = np.concatenate([np.zeros_like(walls), np.tile(v, (len(disc), 1))])
        out = planner.step(pose, pts, velocities=vel)
        guarded += int(out.stats.escape)
        pose = _euler(pose, np.asarray(out.action, np.float64))
        c = c + 0.1 * v
        min_mover = min(min_mover, _true_clearance(pose, disc + c))
        min_walls = min(min_walls, _true_clearance(pose, walls))
    return min_mover, min_walls, guarded


def test_guard_outruns_a_head_on_mover(dune):
    """NRMP alone backs away at max_reverse_speed (0.3 m/s) and is run over by a 0.6 m/s mover;
    the guard sees the plan's clearance vanish within its horizon and backs away faster."""
    hit, _, _ = _corridor_run(dune, CFG, 0.6)
    assert hit <= 0.0
    # (the stall break of the baffle tests is on as well -- one compiled planner for these
    # tests -- and stays idle: a mover is near)
    guard = pl.PlannerConfig(**_GUARD, stall_break_time=2.0)
    mover, walls, guarded = _corridor_run(dune, guard, 0.6)
    assert guarded > 0
    # (backing off while turning brings a corner within 9 cm of a wall; the 384 points exceed
    # dune_max_num, and the nearest 100 are the walls' dense points beside the robot)
    assert mover > 0.1 and walls > 0.05


@pytest.mark.slow
def test_planner_remembers_sensor_poses(dune):
    """``seen_poses`` is a ring of the sensor's poses, newest first; the mount offset applies
    (the planner's wiring; the ring itself: test_policies, without a planner compile)."""
    cfg = pl.PlannerConfig(guard_horizon=10, guard_unseen_speed=1.0, guard_unseen_frames=3,
                           guard_unseen_sensor=(0.5, 0.0, 0.1))
    planner = pl.Planner(cfg=cfg, dune=dune)
    planner.set_path([[10.0, 0.0, 0.0]], pose=[0.0, 0.0, 0.0])
    poses = [np.array([0.0, 0.0, 0.0]), np.array([0.2, 0.0, math.pi / 2])]
    for p in poses:
        out = planner.step(p, np.array([[5.0, 5.0]]))
    st = out.state
    np.testing.assert_array_equal(np.asarray(st.seen_valid), [True, True, False])
    np.testing.assert_allclose(np.asarray(st.seen_poses[:2]),
                               [[0.2, 0.5, math.pi / 2 + 0.1], [0.5, 0.0, 0.1]], atol=1e-5)
    # (the unseen-margin config errors: test_policies' ring test)


def test_heading_sensitivity_only_while_stalled(dune):
    """``heading_sensitivity_stalled``: NRMP's plan is the position-only rows' plan while the
    robot moves and the heading-sensitive rows' plan once the stall counter says stalled."""
    wall = _segment([1.6, -0.2], [2.6, 2.0])  # ahead and to the left, oblique to the heading
    pose = np.array([0.0, 0.0, 0.0], np.float32)

    def plan(cfg, stall):
        p = pl.Planner(dune=dune, cfg=cfg)
        p.set_path([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]], pose=pose)
        p.state = p.state._replace(stall=jnp.asarray(stall, jnp.int32))
        out = p.step(pose, wall)
        return np.asarray(out.opt_controls), bool(out.stats.stall >= 10)

    gated = dataclasses.replace(CFG, heading_sensitivity=False, heading_sensitivity_stalled=True)
    off = dataclasses.replace(CFG, heading_sensitivity=False)
    cap = 30  # (stall_time + stall_relax_time) / dt
    for stall, on_cfg in ((0, off), (cap, CFG)):
        got, long_stall = plan(gated, stall)
        want, _ = plan(on_cfg, stall)
        assert long_stall == (stall == cap)
        np.testing.assert_allclose(got, want, atol=1e-5)
    # the heading rows matter in this scene (stalled: want is the always-on plan), so the two
    # cases test different plans
    assert np.abs(want - plan(off, cap)[0]).max() > 1e-2
    with pytest.raises(ValueError, match="stall policy"):
        dataclasses.replace(off, heading_sensitivity_stalled=True, stall_policy=False)


def test_guard_only_points_reach_the_guard_not_nrmp(params):
    """``nrmp_mask=False`` rows (the memory behind the robot among movers): NRMP and the detour
    plan as if they were absent, the guard's look-ahead checks them."""
    cfg = pl.PlannerConfig(**_GUARD)
    path = pl.make_path(cfg, [[0, 0, 0], [10, 0, 0]])
    state = pl.init_state(cfg, path, jnp.zeros(3))
    pose = jnp.zeros(3)
    far = [[6.0, 4.0]]
    ahead = far + [[1.6, 0.0]]  # 0.8 m in front of the robot's front edge, on the route
    every = np.ones(CFG.max_input_points, bool)
    # (one compiled step: every call passes the mask; all True is the default)
    base = pl.step_jit(params, cfg, state, pose, *_padded(far), nrmp_mask=every)
    both = pl.step_jit(params, cfg, state, pose, *_padded(ahead), nrmp_mask=every)
    only = pl.step_jit(params, cfg, state, pose, *_padded(ahead), nrmp_mask=np.arange(len(every)) != 1)
    # NRMP's plan is the one without the point; with it NRMP slows down in front of it
    np.testing.assert_allclose(np.asarray(only.opt_controls), np.asarray(base.opt_controls), atol=1e-5)
    assert float(both.opt_controls[:, 0].sum()) < float(base.opt_controls[:, 0].sum()) - 0.5
    # the guard sees the point: the plan driving into it is replaced by a safe constant control
    assert not bool(base.stats.danger) and bool(only.stats.danger) and bool(only.stats.escape)
    assert float(only.action[0]) < float(base.action[0])
