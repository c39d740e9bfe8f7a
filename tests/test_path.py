"""Reference path: route lengths against analytic values, Dubins end poses, the reference states."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfneupan_jax import path as P


def _end_pose(start, word, lengths, r):
    pose = tuple(float(v) for v in start)
    for kind, seg in zip(word, lengths):
        pose = P._advance(pose, kind, seg * r, r)
    return np.array(pose)


def test_line_route_length_and_sampling():
    wp = [[0.0, 0.0, 0.0], [3.0, 4.0, 0.0], [3.0, 10.0, 0.0]]
    assert P.route_length(wp, "line") == pytest.approx(11.0)
    path = P.make_path(wp, "line", interval=0.1, max_points=200)
    n = int(path.num)
    assert n == 111
    pts = np.asarray(path.points)
    np.testing.assert_allclose(pts[n - 1, :2], [3.0, 10.0], atol=1e-5)
    np.testing.assert_allclose(pts[n:, :2], np.broadcast_to([3.0, 10.0], (200 - n, 2)), atol=1e-5)
    gaps = np.linalg.norm(np.diff(pts[:n, :2], axis=0), axis=1)
    np.testing.assert_allclose(gaps, 0.1, atol=1e-4)  # the corner (3, 4) is a sample
    # First segment heading atan2(4, 3); the second one pi/2.
    assert pts[5, 2] == pytest.approx(math.atan2(4, 3), abs=1e-6)
    assert pts[n - 2, 2] == pytest.approx(math.pi / 2, abs=1e-6)
    assert np.asarray(path.mask).sum() == n
    assert float(path.length) == pytest.approx(11.0)


def test_line_route_start_prepended_and_last_partial_interval():
    path = P.make_path([[2.5, 0.0, 0.0]], "line", interval=1.0, max_points=8, start=[0, 0, 0])
    np.testing.assert_allclose(np.asarray(path.points)[: int(path.num), 0], [0, 1, 2, 2.5], atol=1e-6)


@pytest.mark.parametrize("r", [1.0, 4.0])
def test_dubins_analytic_lengths(r):
    # Straight ahead: length = distance.
    word, _, length = P.dubins_shortest((0, 0, 0), (10, 0, 0), r)
    assert length == pytest.approx(10.0)
    L = 6.0
    # LSL: straight L then a left half circle -> length L + pi r.
    words = P.dubins_words((0, 0, 0), (L, 2 * r, math.pi), r)
    assert r * sum(words["LSL"]) == pytest.approx(L + math.pi * r)
    assert P.dubins_shortest((0, 0, 0), (L, 2 * r, math.pi), r)[2] == pytest.approx(L + math.pi * r)
    # RSR: the mirror image.
    words = P.dubins_words((0, 0, 0), (L, -2 * r, math.pi), r)
    assert r * sum(words["RSR"]) == pytest.approx(L + math.pi * r)
    # LSR lane change: quarter left, straight L up, quarter right -> pi r + L.
    words = P.dubins_words((0, 0, 0), (2 * r, 2 * r + L, 0.0), r)
    assert r * sum(words["LSR"]) == pytest.approx(math.pi * r + L)
    assert P.dubins_shortest((0, 0, 0), (2 * r, 2 * r + L, 0.0), r)[2] <= math.pi * r + L + 1e-9
    # Any rotation/translation of the problem keeps the lengths.
    c, s = math.cos(0.7), math.sin(0.7)
    g = (1 + c * L - s * 2 * r, -2 + s * L + c * 2 * r, math.pi + 0.7)
    assert P.dubins_shortest((1, -2, 0.7), g, r)[2] == pytest.approx(L + math.pi * r)


def test_dubins_words_reach_goal_and_shortest_is_minimal():
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(300):
        s = rng.uniform(-8, 8, 3)
        g = rng.uniform(-8, 8, 3)
        r = rng.uniform(0.5, 4.0)
        words = P.dubins_words(s, g, r)
        assert {"LSL", "RSR"} <= set(words)  # CSC words with equal turns always exist
        seen |= set(words)
        for w, lengths in words.items():
            assert all(x >= 0 for x in lengths)
            end = _end_pose(s, w, lengths, r)
            np.testing.assert_allclose(end[:2], g[:2], atol=1e-6)
            assert abs(math.remainder(end[2] - g[2], 2 * math.pi)) < 1e-6
        word, lengths, length = P.dubins_shortest(s, g, r)
        assert length == pytest.approx(min(r * sum(v) for v in words.values()))
        assert length >= np.hypot(*(g[:2] - s[:2])) - 1e-9
    assert seen == {"LSL", "RSR", "LSR", "RSL", "RLR", "LRL"}


def test_dubins_route_sampling():
    wp = [[0, 0, 0], [10, 5, math.pi / 2], [0, 12, math.pi]]
    r = 2.0
    expected = P.dubins_shortest(wp[0], wp[1], r)[2] + P.dubins_shortest(wp[1], wp[2], r)[2]
    assert P.route_length(wp, "dubins", r) == pytest.approx(expected)
    path = P.make_path(wp, "dubins", min_radius=r, interval=0.1, max_points=1000)
    n = int(path.num)
    pts = np.asarray(path.points, np.float64)[:n]
    assert n == math.floor(expected / 0.1 + 1e-9) + 1 + (expected % 0.1 > 1e-6)
    np.testing.assert_allclose(pts[-1, :2], [0, 12], atol=1e-4)
    assert abs(math.remainder(pts[-1, 2] - math.pi, 2 * math.pi)) < 1e-4
    gaps = np.linalg.norm(np.diff(pts[:, :2], axis=0), axis=1)
    # Chords of 0.1 m arcs on radius >= 2: between 0.1 * sinc and 0.1.
    assert np.all(gaps[:-1] <= 0.1 + 1e-5) and np.all(gaps[:-1] >= 0.1 * (1 - 0.1**2 / (24 * r**2)) - 1e-5)
    assert np.all(np.abs(np.diff(pts[:, 2])) <= 0.1 / r + 1e-4)  # unwrapped, curvature <= 1/r


def test_make_path_errors():
    with pytest.raises(ValueError, match="path_max_points"):
        P.make_path([[0, 0, 0], [100, 0, 0]], interval=0.1, max_points=100)
    with pytest.raises(ValueError, match="NaN"):
        P.make_path([[0, 0, 0], [np.nan, 0, 0]])
    with pytest.raises(ValueError, match="curve_style"):
        P.make_path([[0, 0, 0], [1, 0, 0]], curve_style="spline")
    with pytest.raises(ValueError, match="at least 2"):
        P.make_path([[0, 0, 0]])
    with pytest.raises(ValueError, match="zero length"):
        P.make_path([[1, 1, 0], [1, 1, 0]])


_REFERENCE = jax.jit(
    P.reference, static_argnames=("horizon", "dt", "ref_speed", "window", "ref_decel", "approach_radius")
)


def _ref(path, pose, progress=0.0):
    return _REFERENCE(
        path, jnp.asarray(pose, jnp.float32), jnp.asarray(progress, jnp.float32),
        horizon=10, dt=0.1, ref_speed=4.0, window=40, ref_decel=2.0, approach_radius=1.0,
    )


def test_reference_spacing_speed_ramp_and_clamp():
    path = P.make_path([[0, 0, 0], [20, 0, 0]], interval=0.1, max_points=400)
    ref = _ref(path, [2.0, 0.3, 0.05])
    s_ref = np.asarray(ref.s_ref)
    np.testing.assert_allclose(s_ref[:, 0], 2.0 + 0.4 * np.arange(11), atol=1e-4)
    np.testing.assert_allclose(s_ref[:, 1:], 0.0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(ref.v_ref), 4.0)
    assert float(ref.progress) == pytest.approx(2.0, abs=1e-4)
    assert float(ref.lateral) == pytest.approx(0.3, abs=1e-4)
    # Near the end: states clamp at the end, v_ref = min(4, sqrt(2 a rem)) ramps to 0.
    ref = _ref(path, [18.5, 0.0, 0.0], progress=18.0)
    s_ref = np.asarray(ref.s_ref)
    np.testing.assert_allclose(s_ref[4:, 0], 20.0, atol=1e-4)
    rem = np.maximum(20.0 - np.minimum(18.5 + 0.4 * np.arange(10), 20.0), 0.0)
    np.testing.assert_allclose(np.asarray(ref.v_ref), np.minimum(4.0, np.sqrt(4.0 * rem)), atol=1e-3)
    assert float(ref.v_ref[-1]) == 0.0


def test_reference_heading_unwrapped_to_pose_and_final_approach():
    path = P.make_path([[0, 0, 0], [10, 0, 0]], interval=0.1, max_points=200)
    ref = _ref(path, [1.0, 0.0, 4 * math.pi + 0.1])
    np.testing.assert_allclose(np.asarray(ref.s_ref)[:, 2], 4 * math.pi, atol=1e-4)
    # Final approach with a lateral offset: headings point from the robot to the end point.
    ref = _ref(path, [9.4, 0.4, 0.0], progress=9.0)
    np.testing.assert_allclose(np.asarray(ref.s_ref)[:, 2], math.atan2(-0.4, 0.6), atol=1e-4)
    # Goal behind the robot: the bearing + pi (reverse) is closer to the heading.
    ref = _ref(path, [10.5, 0.0, 0.0], progress=9.9)
    np.testing.assert_allclose(np.asarray(ref.s_ref)[:, 2], 0.0, atol=1e-4)
    # Speeds: forward when the end is ahead, reversed when it is behind (same ramp).
    ramp = np.minimum(4.0, np.sqrt(4.0 * np.maximum(0.3 - 0.4 * np.arange(10), 0.0)))
    ahead = _ref(path, [9.7, 0.0, 0.0], progress=9.5)
    behind = _ref(path, [9.7, 0.0, math.pi], progress=9.5)
    np.testing.assert_allclose(np.asarray(ahead.v_ref), ramp, atol=1e-3)
    np.testing.assert_allclose(np.asarray(behind.v_ref), -ramp, atol=1e-3)
    np.testing.assert_allclose(np.asarray(behind.s_ref)[:, 2], math.pi, atol=1e-4)
    # Outside the final approach the speeds stay forward whatever the heading.
    far = _ref(path, [5.0, 0.0, math.pi], progress=4.8)
    assert np.all(np.asarray(far.v_ref) > 0)


def test_progress_window_follows_a_loop_and_a_crossing():
    # Closed square loop: start == end.
    loop = [[0, 0, 0], [5, 0, 0], [5, 5, 0], [0, 5, 0], [0, 0, 0]]
    path = P.make_path(loop, interval=0.1, max_points=400)
    arrived = jax.jit(lambda p, po, pr: P.arrived(p, po, pr, 0.1, 1.0))
    pose0 = jnp.asarray([0.0, 0.0, 0.0])
    assert not bool(arrived(path, pose0, jnp.asarray(0.0)))  # at the start of a loop
    progress = jnp.asarray(0.0)
    # Walk along the loop: progress must follow in order and end near 20 m (not jump back to 0).
    states = np.asarray(path.points)[: int(path.num)]
    for st in states[5::5]:
        progress = _ref(path, st, progress).progress
    assert float(progress) == pytest.approx(20.0, abs=0.05)
    assert bool(arrived(path, jnp.asarray(states[-1]), progress))
    # Self-crossing: a route that goes right, up, left and down through its first leg.
    cross = [[0, 0, 0], [6, 0, 0], [6, 3, 0], [3, 3, 0], [3, -3, 0]]
    path = P.make_path(cross, interval=0.1, max_points=400)
    on_first_leg = _ref(path, [3.0, 0.0, 0.0], progress=2.9)
    assert float(on_first_leg.progress) == pytest.approx(3.0, abs=1e-3)
    on_last_leg = _ref(path, [3.0, 0.0, -math.pi / 2], progress=14.9)
    assert float(on_last_leg.progress) == pytest.approx(15.0, abs=1e-3)
