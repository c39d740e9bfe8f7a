"""Robot geometry and kinematics against hand-checked values and the nonlinear unicycle."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfneupan_jax.robot import (
    Robot,
    linearize,
    make_robot,
    point_polygon_distance,
    polygon_halfspaces,
    rectangle_vertices,
    rollout,
    rotation,
    unicycle_step,
)


@pytest.mark.parametrize(
    "vertices",
    [
        [[0, 0], [1, 0]],  # < 3 vertices
        [[1, 0]],
        [[-1, -1], [1, -1], [0.0, -0.2], [1, 1], [-1, 1]],  # non-convex (dent)
        [[-1, -1], [1, -1], [1, -1], [-1, 1]],  # repeated vertex
        [[-1, 0], [0, 0], [1, 0]],  # zero area
        [[-1, -1], [0, -1], [1, -1], [1, 1], [-1, 1]],  # collinear consecutive vertices
        [[1, 1], [2, 1], [2, 2], [1, 2]],  # origin outside
        [[-1, -1], [1, -1], [np.nan, 1], [-1, 1]],  # NaN
        [[0, 0, 0], [1, 0, 0], [0, 1, 0]],  # wrong shape
    ],
)
def test_invalid_polygons_raise(vertices):
    with pytest.raises(ValueError):
        polygon_halfspaces(vertices)
    with pytest.raises(ValueError):
        make_robot(vertices=vertices)


def test_invalid_rectangle_and_arguments_raise():
    with pytest.raises(ValueError):
        make_robot(length=0.0, width=1.0)
    with pytest.raises(ValueError):
        make_robot(length=1.0, width=-2.0)
    with pytest.raises(ValueError):
        make_robot(length=1.0)
    with pytest.raises(ValueError):
        make_robot(vertices=rectangle_vertices(1, 1), length=1.0, width=1.0)
    with pytest.raises(ValueError):
        Robot(vertices=((0.0, 0.0), (1.0, 0.0)))


def test_rectangle_halfspaces():
    robot = make_robot(length=1.6, width=2.0)
    G, h = robot.G, robot.h
    # Counter-clockwise from (-0.8, -1.0): bottom, right, top, left edges.
    np.testing.assert_allclose(G, [[0, -1], [1, 0], [0, 1], [-1, 0]], atol=1e-12)
    np.testing.assert_allclose(h, [1.0, 0.8, 1.0, 0.8], atol=1e-12)
    assert robot.num_edges == 4
    np.testing.assert_allclose(robot.circumradius, np.hypot(0.8, 1.0))
    # Every vertex lies on exactly two edges, and G v <= h.
    margins = robot.vertex_array @ G.T - h
    assert np.all(margins <= 1e-12)
    assert np.all(np.sum(np.abs(margins) < 1e-12, axis=1) == 2)


def test_clockwise_input_gives_same_polygon():
    v = rectangle_vertices(1.6, 2.0)
    G1, h1 = polygon_halfspaces(v)
    G2, h2 = polygon_halfspaces(v[::-1])
    rows1 = {tuple(np.round(np.r_[g, b], 9)) for g, b in zip(G1, h1)}
    rows2 = {tuple(np.round(np.r_[g, b], 9)) for g, b in zip(G2, h2)}
    assert rows1 == rows2
    robot = make_robot(vertices=v[::-1])
    np.testing.assert_allclose(np.sort(robot.h), np.sort(h1))
    hash(robot)  # a static jit argument must be hashable


def test_point_polygon_distance_hand_checked():
    v = rectangle_vertices(1.6, 2.0)  # x in [-0.8, 0.8], y in [-1, 1]
    pts = np.array(
        [
            [2.0, 0.0],  # right of the right edge: 1.2
            [0.0, 3.0],  # above the top edge: 2.0
            [-0.3, -1.5],  # below: 0.5
            [1.8, 2.0],  # past the corner (0.8, 1): sqrt(2)
            [-3.8, -5.0],  # past the corner (-0.8, -1): 5
            [0.0, 0.0],  # inside: 0
            [0.8, 0.3],  # on the boundary: 0
        ]
    )
    expected = [1.2, 2.0, 0.5, np.sqrt(2.0), 5.0, 0.0, 0.0]
    np.testing.assert_allclose(point_polygon_distance(pts, v), expected, atol=1e-12)
    # A triangle: distance from (0, -2) to the edge y = -1 between (-1,-1) and (1,-1) is 1.
    tri = np.array([[-1.0, -1.0], [1.0, -1.0], [0.0, 1.0]])
    np.testing.assert_allclose(point_polygon_distance([[0.0, -2.0], [0.0, 2.0]], tri), [1.0, 1.0])


def test_rotation():
    th = jnp.array([0.0, 0.5, -2.0])
    R = rotation(th)
    assert R.shape == (3, 2, 2)
    np.testing.assert_allclose(R @ jnp.swapaxes(R, -1, -2), np.broadcast_to(np.eye(2), (3, 2, 2)), atol=1e-6)
    np.testing.assert_allclose(rotation(jnp.pi / 2) @ jnp.array([1.0, 0.0]), [0.0, 1.0], atol=1e-6)


def test_rollout_matches_steps():
    s0 = jnp.array([1.0, -2.0, 0.3])
    u = jnp.stack([jnp.linspace(0.5, 2.0, 7), jnp.linspace(-1.0, 1.0, 7)], axis=-1)
    traj = rollout(s0, u, 0.1)
    s = s0
    assert traj.shape == (8, 3)
    for k in range(7):
        s = unicycle_step(s, u[k], 0.1)
        np.testing.assert_allclose(traj[k + 1], s, atol=1e-6)


def test_linearize_exact_at_nominal_and_first_order_nearby():
    with jax.enable_x64(True):
        rng = np.random.default_rng(0)
        T, dt = 6, 0.1
        s_bar = jnp.asarray(rng.normal(size=(T, 3)) * np.array([3.0, 3.0, 2.0]))
        u_bar = jnp.asarray(rng.normal(size=(T, 2)) * np.array([2.0, 1.0]))
        A, B, c = linearize(s_bar, u_bar, dt)
        assert A.shape == (T, 3, 3) and B.shape == (T, 3, 2) and c.shape == (T, 3)
        lin = lambda s, u: jnp.einsum("tij,tj->ti", A, s) + jnp.einsum("tij,tj->ti", B, u) + c
        np.testing.assert_allclose(lin(s_bar, u_bar), unicycle_step(s_bar, u_bar, dt), atol=1e-12)
        ds = jnp.asarray(rng.normal(size=(T, 3)))
        du = jnp.asarray(rng.normal(size=(T, 2)))
        errs = []
        for eps in (1e-2, 5e-3, 2.5e-3):
            exact = unicycle_step(s_bar + eps * ds, u_bar + eps * du, dt)
            errs.append(float(jnp.max(jnp.abs(lin(s_bar + eps * ds, u_bar + eps * du) - exact))))
        # The residual is second order: halving the perturbation quarters it.
        assert errs[0] < 1e-3
        np.testing.assert_allclose(errs[0] / errs[1], 4.0, rtol=0.05)
        np.testing.assert_allclose(errs[1] / errs[2], 4.0, rtol=0.05)
        # Jacobians agree with autodiff of the nonlinear step.
        JA = jax.vmap(jax.jacfwd(unicycle_step, argnums=0), in_axes=(0, 0, None))(s_bar, u_bar, dt)
        JB = jax.vmap(jax.jacfwd(unicycle_step, argnums=1), in_axes=(0, 0, None))(s_bar, u_bar, dt)
        np.testing.assert_allclose(A, JA, atol=1e-12)
        np.testing.assert_allclose(B, JB, atol=1e-12)
