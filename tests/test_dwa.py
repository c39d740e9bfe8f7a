"""DWA baseline: closed loops on the unicycle, rollouts and clearances against numpy references,
the dynamic window, jit/vmap behaviour and boundary errors.

Closed loops integrate the unicycle in numpy (forward Euler, IR-SIM's diff kinematics) with the
planner's action and measure the true clearance with the exact point-to-polygon distance
(:func:`mfneupan_jax.robot.point_polygon_distance`).
"""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfneupan_jax import dwa
from mfneupan_jax.config import ConfigError
from mfneupan_jax.dune import polygon_clearance
from mfneupan_jax.robot import make_robot, point_polygon_distance

CFG = dwa.DWAConfig()
ROBOT = make_robot(length=1.6, width=2.0)
GEOM = dwa.geometry(ROBOT)
# the building blocks jitted once (op-by-op dispatch would compile every primitive)
_rollout = jax.jit(dwa.rollout_controls, static_argnums=0)
_clearance = jax.jit(dwa.rollout_clearance)
_distance = jax.jit(dwa.polygon_distance)
_window = jax.jit(dwa.dynamic_window, static_argnums=0)
_grid = jax.jit(dwa.control_grid, static_argnums=0)


def _euler(pose, action, dt=0.1):
    x, y, th = pose
    v, w = action
    return np.array([x + dt * v * math.cos(th), y + dt * v * math.sin(th), th + dt * w])


def _true_clearance(pose, points):
    c, s = math.cos(pose[2]), math.sin(pose[2])
    local = (np.asarray(points, np.float64) - pose[:2]) @ np.array([[c, -s], [s, c]])
    return float(np.min(point_polygon_distance(local, ROBOT.vertex_array)))


def _closed_loop(planner, pose, points=None, steps=300):
    pose = np.asarray(pose, np.float64)
    actions, clearances, length = [], [], 0.0
    out = None
    for _ in range(steps):
        out = planner.step(pose, points)
        if bool(out.arrived):
            break
        a = np.asarray(out.action, np.float64)
        actions.append(a)
        new = _euler(pose, a)
        length += float(np.linalg.norm(new[:2] - pose[:2]))
        pose = new
        if points is not None:
            clearances.append(_true_clearance(pose, points))
    return pose, out, np.array(actions), np.array(clearances), length


def _block(cx, cy, half=0.5, n=11):
    """Boundary points of a square obstacle ``2 half`` wide centred at ``(cx, cy)``."""
    s = np.linspace(-half, half, n)
    return np.concatenate([
        np.stack([cx - half + 0 * s, cy + s], 1), np.stack([cx + half + 0 * s, cy + s], 1),
        np.stack([cx + s, cy - half + 0 * s], 1), np.stack([cx + s, cy + half + 0 * s], 1),
    ])


def _assert_in_window(actions, cfg=CFG):
    """Every action in the speed box and within max_accel * dt of the previous one (rest first)."""
    prev = np.zeros(2)
    reach = np.asarray(cfg.max_accel) * cfg.step_time + 1e-5
    for a in actions:
        assert -cfg.max_reverse_speed - 1e-6 <= a[0] <= cfg.speed_limit + 1e-6
        assert abs(a[1]) <= cfg.max_speed[1] + 1e-6
        assert np.all(np.abs(a - prev) <= reach), (a, prev)
        prev = a


# --------------------------------------------------------------------------------------------
# Closed loops
# --------------------------------------------------------------------------------------------


def test_free_straight_route_is_driven_to_the_end():
    planner = dwa.DWAPlanner()
    planner.set_path([[20.0, 0.0, 0.0]], pose=[0.0, 0.0, 0.0])
    pose, out, actions, _, length = _closed_loop(planner, [0.0, 0.0, 0.0])
    assert bool(out.arrived)
    assert np.linalg.norm(pose[:2] - [20.0, 0.0]) <= CFG.arrive_threshold
    assert 19.8 <= length <= 20.2
    assert actions[:, 0].max() == pytest.approx(CFG.ref_speed, abs=1e-5)  # cruises at the cap
    _assert_in_window(actions)


def test_obstacle_on_the_route_is_passed_with_clearance():
    """A 1 m block 10 m ahead, 0.3 m off the route line (the 2 m wide robot cannot pass it
    straight): DWA goes around it, keeps a true clearance > 0 all along, then reaches the end."""
    obstacle = _block(10.5, 0.3)
    planner = dwa.DWAPlanner()
    planner.set_path([[20.0, 0.0, 0.0]], pose=[0.0, 0.0, 0.0])
    pose, out, actions, clear, length = _closed_loop(planner, [0.0, 0.0, 0.0], obstacle)
    assert bool(out.arrived)
    assert clear.min() > 0.05
    assert length > 20.0  # a detour, not a pass through
    _assert_in_window(actions)


def test_wall_across_the_route_stops_the_robot_without_contact():
    """No way through: the robot must stop in front of the wall, never touch it."""
    wall = np.stack([np.full(81, 8.0), np.linspace(-6.0, 6.0, 81)], 1)
    planner = dwa.DWAPlanner()
    planner.set_path([[20.0, 0.0, 0.0]], pose=[0.0, 0.0, 0.0])
    pose, out, actions, clear, _ = _closed_loop(planner, [0.0, 0.0, 0.0], wall, steps=200)
    assert not bool(out.arrived)
    assert clear.min() > 0.05
    assert np.abs(actions[-20:, 0]).max() < 1e-6  # at rest in the end
    _assert_in_window(actions)


# --------------------------------------------------------------------------------------------
# Building blocks against independent references
# --------------------------------------------------------------------------------------------


def test_polygon_distance_matches_the_exact_distance():
    rng = np.random.default_rng(0)
    q = rng.uniform(-3.0, 3.0, (2000, 2)).astype(np.float32)
    d = np.asarray(_distance(GEOM, jnp.asarray(q[:, 0]), jnp.asarray(q[:, 1])))
    ref = point_polygon_distance(q, ROBOT.vertex_array)
    outside = ref > 0
    np.testing.assert_allclose(d[outside], ref[outside], atol=1e-5)
    # inside: minus the depth, like polygon_clearance
    signed = np.asarray(polygon_clearance(jnp.asarray(q), GEOM.G, GEOM.h))
    np.testing.assert_allclose(d, signed, atol=1e-5)
    assert np.all(d[~outside] <= 0)


def test_rollout_clearance_hand_case():
    """Straight at 1 m/s for 2 s towards a point 3 m ahead: the front edge (x = 0.8) ends 0.2 m
    short of it."""
    U = jnp.asarray([[1.0, 0.0]])
    S = _rollout(CFG, jnp.zeros(3), U)
    np.testing.assert_allclose(np.asarray(S[0, :, 0]), 0.1 * np.arange(CFG.horizon + 1), atol=1e-6)
    pts = jnp.asarray([[3.0, 0.5], [0.0, 0.0]])
    valid = jnp.asarray([True, False])  # the second point (inside the robot) is padding
    c = _clearance(GEOM, S[:, 1:], pts, valid)
    np.testing.assert_allclose(np.asarray(c[0]), 3.0 - 0.8 - 0.1 * np.arange(1, 21), atol=1e-5)
    assert float(jnp.min(c)) == pytest.approx(0.2, abs=1e-5)
    # no valid point: +inf
    assert np.isinf(np.asarray(_clearance(GEOM, S, pts, jnp.zeros(2, bool)))).all()


def test_rollout_clearance_matches_brute_force_numpy():
    rng = np.random.default_rng(3)
    pose = np.array([1.0, -2.0, 0.7])
    U = np.array([[2.0, 1.0], [3.5, -0.4], [0.0, 2.5], [1.0, 0.0]])
    pts = rng.uniform(-6.0, 10.0, (60, 2))
    S = np.asarray(_rollout(CFG, jnp.asarray(pose, jnp.float32), jnp.asarray(U, jnp.float32)))
    c = np.asarray(_clearance(GEOM, jnp.asarray(S), jnp.asarray(pts, jnp.float32),
                                         jnp.ones(len(pts), bool)))
    for i, u in enumerate(U):
        p = pose.copy()
        for k in range(CFG.horizon + 1):
            np.testing.assert_allclose(S[i, k], p, atol=1e-4)
            assert c[i, k] == pytest.approx(max(_true_clearance(p, pts), 0.0), abs=1e-4) or (
                c[i, k] <= 0 and _true_clearance(p, pts) == 0.0)
            p = _euler(p, u)


def test_arc_rollout_is_the_continuous_unicycle():
    cfg = dwa.DWAConfig(rollout_model="arc")
    U = np.array([[2.0, 1.0], [3.0, -2.5], [1.5, 0.0], [0.0, 1.0], [2.0, 1e-7]])
    pose = np.array([0.5, 1.0, -0.3])
    S = np.asarray(_rollout(cfg, jnp.asarray(pose, jnp.float32), jnp.asarray(U, jnp.float32)))
    for i, (v, w) in enumerate(U):
        p = pose.copy()
        fine = 200  # substeps of one control step
        for k in range(1, cfg.horizon + 1):
            for _ in range(fine):
                p = _euler(p, (v, w), cfg.step_time / fine)
            np.testing.assert_allclose(S[i, k], p, atol=2e-3)


def test_dynamic_window_and_grid():
    lo, hi = _window(CFG, jnp.asarray([3.0, -2.9]))
    np.testing.assert_allclose(np.asarray(lo), [2.2, -3.0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(hi), [3.8, -2.6], atol=1e-6)
    U = np.asarray(_grid(CFG, lo, hi))
    assert U.shape == (CFG.v_samples * CFG.w_samples, 2)
    assert U[:, 0].min() == pytest.approx(2.2) and U[:, 0].max() == pytest.approx(3.8)
    # from rest: stopping, turning in place and driving straight are exact candidates
    lo, hi = _window(dwa.DWAConfig(max_reverse_speed=0.3), jnp.asarray([0.1, 0.05]))
    U = np.asarray(_grid(CFG, lo, hi))
    assert np.any(np.all(U == 0.0, axis=1))
    assert U[:, 0].min() == pytest.approx(-0.3) and U[:, 1].min() == pytest.approx(-0.25)


def test_nothing_admissible_takes_the_safest_control():
    """Boxed in by points 5 cm off every edge: no candidate keeps the safety margin; the action
    is the candidate of largest rollout clearance, within the window."""
    sides = np.linspace(-0.7, 0.7, 8)
    pts = np.concatenate([np.stack([np.full(8, 0.85), sides], 1), np.stack([np.full(8, -0.85), sides], 1),
                          np.stack([sides, np.full(8, 1.05)], 1), np.stack([sides, np.full(8, -1.05)], 1)])
    planner = dwa.DWAPlanner()
    planner.set_path([[20.0, 0.0, 0.0]], pose=[0.0, 0.0, 0.0])
    planner.state = planner.state._replace(last_action=jnp.asarray([0.5, 0.0], jnp.float32))
    out = planner.step([0.0, 0.0, 0.0], pts)
    assert bool(out.stats.fallback) and int(out.stats.num_admissible) == 0
    lo, hi = _window(CFG, jnp.asarray([0.5, 0.0]))
    U = _grid(CFG, lo, hi)
    S = _rollout(CFG, jnp.zeros(3), U)
    c = np.asarray(jnp.min(_clearance(GEOM, S[:, 1:], jnp.asarray(pts, jnp.float32),
                                                 jnp.ones(len(pts), bool)), axis=-1))
    a = np.asarray(out.action)
    i = int(np.argmin(np.abs(np.asarray(U) - a).sum(axis=1)))
    assert c[i] >= c.max() - 1e-3
    assert float(out.stats.chosen_clearance) == pytest.approx(c[i], abs=1e-5)
    assert np.all(a >= np.asarray(lo) - 1e-6) and np.all(a <= np.asarray(hi) + 1e-6)


def test_arrival_brakes_within_the_window():
    planner = dwa.DWAPlanner()
    planner.set_path([[5.0, 0.0, 0.0]], pose=[0.0, 0.0, 0.0])
    planner.state = planner.state._replace(progress=jnp.float32(4.9), last_action=jnp.asarray([1.5, 0.2], jnp.float32))
    out = planner.step([4.95, 0.0, 0.0])
    assert bool(out.arrived)
    np.testing.assert_allclose(np.asarray(out.action), [0.7, 0.0], atol=1e-6)


# --------------------------------------------------------------------------------------------
# jit / vmap, inputs
# --------------------------------------------------------------------------------------------


def _scene(seed, n_real):
    rng = np.random.default_rng(seed)
    P = np.zeros((CFG.max_input_points, 2), np.float32)
    M = np.zeros((CFG.max_input_points,), bool)
    P[:n_real] = rng.uniform(-2.0, 12.0, (n_real, 2))
    M[:n_real] = True
    # keep the start pose free
    M &= np.linalg.norm(P - rng.uniform(-0.5, 0.5, 2), axis=1) > 2.0
    return P, M


def test_vmap_equals_per_element_calls():
    path = dwa.make_path(CFG, [[0.0, 0.0, 0.0], [12.0, 3.0, 0.0]])
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.5, 0.3], [2.0, -0.2, -0.2]], np.float32)
    lasts = np.array([[0.0, 0.0], [1.5, 0.3], [3.0, -1.0]], np.float32)
    scenes = [_scene(s, n) for s, n in ((0, 5), (1, 80), (2, 0))]
    states = [dwa.init_state(CFG, path, velocity=u) for u in lasts]
    batched = jax.tree.map(lambda *x: jnp.stack(x), *states)
    P = np.stack([s[0] for s in scenes])
    M = np.stack([s[1] for s in scenes])
    out_b = jax.jit(jax.vmap(functools.partial(dwa.step, CFG), in_axes=(None, 0, 0, 0, 0)))(
        GEOM, batched, poses, P, M)
    for i in range(3):
        out_i = dwa.step_jit(CFG, GEOM, states[i], poses[i], P[i], M[i])
        for a, b in zip(jax.tree.leaves(out_i), jax.tree.leaves(jax.tree.map(lambda x: x[i], out_b))):
            a, b = np.asarray(a), np.asarray(b)
            if np.issubdtype(a.dtype, np.floating):
                np.testing.assert_allclose(b, a, atol=1e-5, rtol=1e-5)
            else:
                np.testing.assert_array_equal(b, a)


def test_no_recompile_when_point_count_changes():
    planner = dwa.DWAPlanner()
    planner.set_path([[10.0, 0.0, 0.0]], pose=[0.0, 0.0, 0.0])
    planner.step([0.0, 0.0, 0.0], [[5.0, 2.0]])
    size = dwa.step_jit._cache_size()
    rng = np.random.default_rng(1)
    for n in (0, 7, 150, 700):
        planner.step([0.1, 0.0, 0.0], rng.uniform(3.0, 9.0, (n, 2)))
    planner.step([0.1, 0.0, 0.0], None)
    assert dwa.step_jit._cache_size() == size


def test_non_finite_points_are_dropped():
    pts = np.array([[4.0, 0.5], [np.nan, 1.0], [3.0, np.inf], [5.0, -1.0]])
    planner = dwa.DWAPlanner()
    planner.set_path([[10.0, 0.0, 0.0]], pose=[0.0, 0.0, 0.0])
    out = planner.step([0.0, 0.0, 0.0], pts)
    planner.reset([0.0, 0.0, 0.0])
    ref = planner.step([0.0, 0.0, 0.0], pts[[0, 3]])
    assert int(out.stats.num_points) == 2
    np.testing.assert_allclose(np.asarray(out.action), np.asarray(ref.action), atol=1e-6)
    # inside the jitted step, masked garbage is ignored too
    path = dwa.make_path(CFG, [[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    P, M = np.zeros((CFG.max_input_points, 2), np.float32), np.zeros(CFG.max_input_points, bool)
    P[:2], M[:2] = [[4.0, 0.5], [5.0, -1.0]], True
    P[2:4], M[2:4] = np.nan, True  # masked in but not finite
    P[4] = [1.0, 0.0]  # inside the robot but masked out
    out = dwa.step_jit(CFG, GEOM, dwa.init_state(CFG, path), jnp.zeros(3), P, M)
    np.testing.assert_allclose(np.asarray(out.action), np.asarray(ref.action), atol=1e-6)


def test_overflow_keeps_the_nearest_points():
    """Beyond max_input_points the nearest points are kept: a wall 5 m ahead of a robot driving at
    3 m/s, hidden among 10,000 far points, gives the action of the wall alone (a uniform stride
    would keep a few wall points at most)."""
    wall = np.stack([np.full(60, 5.0), np.linspace(-3.0, 3.0, 60)], 1)
    rng = np.random.default_rng(0)
    r, a = rng.uniform(30.0, 40.0, 10_000), rng.uniform(-np.pi, np.pi, 10_000)
    far = np.stack([r * np.cos(a), r * np.sin(a)], 1)
    actions = []
    for pts in (wall, np.concatenate([far[:5_000], wall, far[5_000:]]), None):
        planner = dwa.DWAPlanner()
        planner.set_path([[20.0, 0.0, 0.0]], pose=[0.0, 0.0, 0.0])
        planner.state = planner.state._replace(last_action=jnp.asarray([3.0, 0.0], jnp.float32))
        out = planner.step([0.0, 0.0, 0.0], pts)
        actions.append(np.asarray(out.action))
        if pts is not None and len(pts) > CFG.max_input_points:
            assert int(out.stats.num_points) == CFG.max_input_points
            assert planner.n_dropped_total == len(pts) - CFG.max_input_points
    np.testing.assert_allclose(actions[1], actions[0], atol=1e-6)
    assert actions[0][0] < 3.0 < actions[2][0]  # the wall slows it down; free, it speeds up


def test_bad_inputs_raise_value_errors():
    planner = dwa.DWAPlanner()
    with pytest.raises(ValueError, match="set_path"):
        planner.step([0.0, 0.0, 0.0], None)
    with pytest.raises(ValueError, match="set_path"):
        planner.reset([0.0, 0.0, 0.0])
    with pytest.raises(ValueError):
        planner.set_path([[np.nan, 0.0, 0.0], [1.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="curve_style"):
        planner.set_path([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], curve_style="spline")
    planner.set_path([[5.0, 0.0, 0.0]], pose=[0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="pose"):
        planner.step([0.0, np.nan, 0.0], None)
    with pytest.raises(ValueError, match="pose"):
        planner.step([0.0, 0.0], None)
    with pytest.raises(ValueError, match="points"):
        planner.step([0.0, 0.0, 0.0], np.zeros((4, 3)))
    for bad in (dict(v_samples=1), dict(horizon=0), dict(step_time=0.0), dict(max_reverse_speed=-0.1),
                dict(max_speed=(0.0, 3.0)), dict(safety_margin=-0.1), dict(clearance_cap=0.0),
                dict(rollout_model="rk4"), dict(weights=dwa.DWAWeights(goal=-1.0)),
                dict(max_points=0), dict(lookahead=0.0)):
        with pytest.raises(ValueError):
            dwa.DWAConfig(**bad)


def test_config_errors_raise_config_error():
    with pytest.raises(ConfigError, match="ref_sped"):
        dwa.DWAPlanner.from_dict({"ref_sped": 3.0})
    with pytest.raises(ConfigError, match="gaol"):
        dwa.DWAPlanner.from_dict({"weights": {"gaol": 1.0}})
    with pytest.raises(ConfigError, match="lenght"):
        dwa.DWAPlanner.from_dict({}, {"lenght": 1.6, "width": 2.0})
    with pytest.raises(ConfigError):
        dwa.DWAPlanner.from_dict({"horizon": "long"})
    planner = dwa.DWAPlanner.from_dict(
        {"horizon": 15, "max_speed": [6, 2], "weights": {"path": 0.3}},
        {"vertices": None, "length": 1.0, "width": 1.2})
    assert planner.cfg.horizon == 15 and planner.cfg.max_speed == (6.0, 2.0)
    assert planner.cfg.weights == dwa.DWAWeights(path=0.3)
    assert planner.robot == make_robot(length=1.0, width=1.2)


def test_irsim_controller_interface():
    from mfneupan_jax.sim.controllers import ControlResult, Observation, dwa_controller  # noqa: PLC0415

    ctrl = dwa_controller({}, {"vertices": None, "length": 1.6, "width": 2.0})
    ctrl.reset(np.zeros(3), np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]]), "line", 4.0)
    res = ctrl.act(Observation(np.zeros(3), np.array([[6.0, 3.0]]), None, 0))
    assert isinstance(res, ControlResult) and res.action.shape == (2,)
    assert np.all(np.isfinite(res.action)) and not res.arrived
    assert res.extra["opt_states"].shape == (CFG.horizon + 1, 3)
