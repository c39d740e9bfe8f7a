"""The grid re-route (mfneupan_jax.reroute): the distance field against Dijkstra (scipy), the
descent's path cost, and the planner round a block on the route that it parks in front of
without it."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from mfneupan_jax import path as path_lib
from mfneupan_jax import planner as pl
from mfneupan_jax import reroute
from mfneupan_jax.dune import load_dune

from test_planner import _GUARD, _euler, _true_clearance

_MOVES = [(di, dj) for di in (-1, 0, 1) for dj in (-1, 0, 1) if (di, dj) != (0, 0)]


def _graph(cost, cell):
    """The 8-connected grid as a sparse graph: a move costs its length times the cell entered."""
    n0, n1 = cost.shape
    rows, cols, w = [], [], []
    for i in range(n0):
        for j in range(n1):
            for di, dj in _MOVES:
                a, b = i + di, j + dj
                if 0 <= a < n0 and 0 <= b < n1:
                    rows.append(i * n1 + j)
                    cols.append(a * n1 + b)
                    w.append(math.hypot(di, dj) * cell * cost[a, b])
    return csr_matrix((w, (rows, cols)), shape=(n0 * n1, n0 * n1))


@pytest.fixture(scope="module")
def dune():
    return load_dune()[0]


def test_distance_field_is_dijkstras():
    rng = np.random.default_rng(0)
    n, cell = 14, 0.3
    cost = rng.uniform(1.0, 5.0, (n, n))
    cost[3:11, 6] = reroute.BLOCKED  # a wall with gaps at both ends
    target = 2 * n + 12
    D = np.asarray(reroute.distance_field(jnp.asarray(cost), target, cell, 2 * n * n))
    # cost-to-go: shortest paths *to* the target, i.e. from it on the reversed graph
    ref = dijkstra(_graph(cost, cell).T, indices=target)
    np.testing.assert_allclose(D.reshape(-1), ref, rtol=1e-5)
    # the descent from a far cell follows a shortest path: its move costs add up to D there
    start = (12, 1)
    cells = np.asarray(reroute.descend(jnp.asarray(D), jnp.asarray(cost), start, cell, 4 * n))
    assert tuple(cells[-1]) == divmod(target, n)
    total = sum(math.hypot(*(b - a)) * cell * cost[tuple(b)] for a, b in zip(cells[:-1], cells[1:])
                if np.any(b != a))
    assert total == pytest.approx(D[start], rel=1e-5)
    assert np.all(np.abs(np.diff(cells, axis=0)) <= 1)  # neighbour moves only


def test_cell_costs():
    c = np.asarray(reroute.cell_costs(jnp.asarray([0.5, 1.29, 1.3, 1.8, 2.3, 5.0]), 1.3, 1.0, 4.0))
    np.testing.assert_allclose(c, [reroute.BLOCKED, reroute.BLOCKED, 5.0, 3.0, 1.0, 1.0])


def _block(radius=2.5, centre=(10.0, 0.0), n=60):
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([centre[0] + radius * np.cos(ang), centre[1] + radius * np.sin(ang)], axis=1)


def test_plan_goes_round_a_block_and_keeps_to_its_side(dune):
    cfg = pl.PlannerConfig(reroute_cells=64)
    block = _block()
    path = path_lib.make_path(np.array([[0.0, 0.0, 0.0], [20.0, 0.0, 0.0]]))
    pose = jnp.asarray([5.5, 0.0, 0.0], jnp.float32)
    ref = path_lib.reference(path, pose, jnp.float32(5.5), 10, 0.1, 4.0, 40, 2.0, 1.0)
    valid = jnp.ones(len(block), bool)
    rr = reroute.plan(cfg, dune.h, path, pose, ref, jnp.asarray(block, jnp.float32), valid)
    assert bool(rr.use) and bool(rr.blocked)
    xy = np.asarray(rr.s_ref)[:, :2]
    np.testing.assert_allclose(xy[0], [5.5, 0.0], atol=1e-6)
    gaps = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    assert np.all(gaps <= 0.4 + 1e-4)  # the route's reference speed, 4 m/s x 0.1 s
    assert abs(xy[-1, 1]) > 1.5  # off the route, round the block
    clearance = np.min(np.linalg.norm(xy[:, None] - block[None], axis=-1))
    assert clearance >= float(np.max(dune.h)) + cfg.reroute_clearance - 0.5 * cfg.reroute_cell
    # the last step's side is kept: with a mirror image of the previous plan, the other side
    mirrored = np.asarray(rr.s_ref)[:, :2] * [1.0, -1.0]
    side = np.sign(xy[-1, 1])
    again = reroute.plan(cfg, dune.h, path, pose, ref, jnp.asarray(block, jnp.float32), valid,
                         jnp.asarray(mirrored, jnp.float32))
    assert np.sign(np.asarray(again.s_ref)[-1, 1]) == -side
    # only static points block cells: the same points as movers leave the route as it is
    fast = reroute.plan(cfg, dune.h, path, pose, ref, jnp.asarray(block, jnp.float32),
                        jnp.zeros(len(block), bool))
    assert not bool(fast.use) and not bool(fast.blocked)


def test_planner_reroutes_round_a_block_it_would_park_in_front_of(dune):
    """A 5 m block straight on the route: the multi-frame planner's settings park in front of it
    for the whole minute (the slow test below), with the grid re-route the robot goes round it
    in seconds, never touching it."""
    block = _block()
    cfg = pl.PlannerConfig(**_GUARD, stall_break_time=2.0, reroute_cells=64)
    planner = pl.Planner(cfg=cfg, dune=dune)
    planner.set_path([[20.0, 0.0, 0.0]], pose=[0.0, 0.0, 0.0])
    pose, rerouted, clear = np.zeros(3), 0, []
    for _ in range(300):
        out = planner.step(pose, block)
        if bool(out.arrived):
            break
        rerouted += int(out.stats.reroute)
        pose = _euler(pose, np.asarray(out.action, np.float64))
        clear.append(_true_clearance(pose, block))
    assert bool(out.arrived), pose
    assert rerouted > 0 and min(clear) > cfg.collision_threshold
    with pytest.raises(ValueError, match="reroute_cells"):
        pl.PlannerConfig(reroute_cells=4)
    with pytest.raises(ValueError, match="reroute_keep"):
        pl.PlannerConfig(reroute_keep=0.0)


@pytest.mark.slow
def test_without_the_reroute_the_robot_parks_at_the_block(dune):
    block = _block()
    planner = pl.Planner(cfg=pl.PlannerConfig(**_GUARD, stall_break_time=2.0), dune=dune)
    planner.set_path([[20.0, 0.0, 0.0]], pose=[0.0, 0.0, 0.0])
    pose = np.zeros(3)
    for _ in range(300):
        out = planner.step(pose, block)
        pose = _euler(pose, np.asarray(out.action, np.float64))
    assert not bool(out.arrived) and pose[0] < 10.0


def test_reroute_mask_keeps_points_off_the_grid(dune):
    """``reroute_mask=False`` rows never count as static for the grid: the block straight on the
    route is re-routed round with the mask all True (the default) and not with it all False,
    where NRMP still sees the block (its plan slows down in front of it)."""
    cfg = pl.PlannerConfig(**_GUARD, reroute_cells=64)
    params = pl.PlannerParams(pl.PlannerWeights(), dune)
    path = pl.make_path(cfg, [[0, 0, 0], [20, 0, 0]])
    state = pl.init_state(cfg, path, jnp.zeros(3))
    block = jnp.asarray(_block(centre=(6.0, 0.0)), jnp.float32)  # free route beyond it within 10 m
    valid = jnp.ones(block.shape[0], bool)
    step = lambda rr: pl.step_jit(params, cfg, state, jnp.zeros(3), block, valid,  # noqa: E731
                                  reroute_mask=rr)
    on, off = step(valid), step(jnp.zeros_like(valid))
    assert bool(on.stats.reroute) and not bool(off.stats.reroute)
    empty = pl.step_jit(params, cfg, state, jnp.zeros(3), block, jnp.zeros_like(valid),
                        reroute_mask=valid)
    assert not bool(empty.stats.reroute)
    assert float(off.opt_controls[:, 0].sum()) < float(empty.opt_controls[:, 0].sum())
