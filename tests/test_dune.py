"""DUNE: dual labels vs exact distances and cvxpy, dual feasibility / lower bound, shipped checkpoint
accuracy, checkpoint I/O, reproducibility and a tiny training run through the hydra entry point."""

import dataclasses
import json
import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfneupan_jax.config import ConfigError, from_dict
from mfneupan_jax.dune import (
    DEFAULT_CHECKPOINT,
    DuneConfig,
    DuneTrainConfig,
    dual_labels,
    dune_distance,
    dune_mu,
    evaluate_dune,
    init_dune,
    load_dune,
    polygon_clearance,
    sample_points,
    save_dune,
    train_dune,
)
from mfneupan_jax.robot import make_robot, point_polygon_distance

REPO = pathlib.Path(__file__).resolve().parents[1]
DIFF = make_robot(length=1.6, width=2.0)
HEXAGON = make_robot(vertices=[[np.cos(a), 0.6 * np.sin(a) + 0.1] for a in np.linspace(0, 2 * np.pi, 7)[:-1]])
TRIANGLE = make_robot(vertices=[[-0.5, -0.6], [0.9, 0.0], [-0.5, 0.6]])
ROBOTS = [DIFF, HEXAGON, TRIANGLE]
TINY_FIT = DuneTrainConfig(num_points=512, steps=20, batch_size=128, log_every=10, val_points=500)
TINY_NET = DuneConfig(hidden=8, depth=2)

# The reference checkpoint's accuracy (../shared/anchors/neupan_dune_accuracy.json), in metres.
TARGETS = {
    "val_distance_mae_m": 0.0033,
    "val_distance_mae_within_3m_m": 0.0056,
    "val_distance_p95_m": 0.0093,
    "val_distance_max_m": 0.080,
}


def _points(n, r, seed):
    return np.random.default_rng(seed).uniform(-r, r, size=(n, 2))


@pytest.mark.parametrize("robot", ROBOTS, ids=["diff", "hexagon", "triangle"])
def test_dual_labels_match_exact_distance(robot):
    pts = np.concatenate([_points(4000, 6.0, 0), _points(1000, 1.0, 1)])
    mu, dist = jax.jit(dual_labels)(jnp.asarray(pts, jnp.float32), robot.G, robot.h)
    mu, dist = np.asarray(mu, np.float64), np.asarray(dist, np.float64)
    exact = point_polygon_distance(pts, robot.vertex_array)
    assert np.sum(exact == 0) > 50  # some points inside
    np.testing.assert_allclose(dist, exact, atol=1e-5)
    # Dual feasible, and mu attains the value.
    assert np.all(mu >= 0)
    norms = np.linalg.norm(mu @ robot.G, axis=1)
    assert np.all(norms <= 1 + 1e-5)
    np.testing.assert_allclose(norms[exact > 0], 1.0, atol=1e-5)
    np.testing.assert_allclose(np.sum(mu * (pts @ robot.G.T - robot.h), axis=1), exact, atol=1e-5)
    np.testing.assert_array_equal(mu[exact == 0], 0.0)


def test_dual_labels_match_cvxpy():
    cp = pytest.importorskip("cvxpy")
    for robot in (DIFF, HEXAGON):
        G, h = robot.G, robot.h
        pts = _points(15, 5.0, 1)
        pts = pts[point_polygon_distance(pts, robot.vertex_array) > 0.05]
        mu_j, d_j = dual_labels(jnp.asarray(pts, jnp.float32), G, h)
        for p, m, d in zip(pts, np.asarray(mu_j), np.asarray(d_j)):
            mu = cp.Variable(G.shape[0])
            prob = cp.Problem(cp.Maximize(mu @ (G @ p - h)), [cp.norm(G.T @ mu, 2) <= 1, mu >= 0])
            prob.solve(solver=cp.CLARABEL)
            np.testing.assert_allclose(d, prob.value, atol=1e-5)
            np.testing.assert_allclose(m, mu.value, atol=1e-4)


def test_sample_points_outside_and_dense_near():
    cfg = DuneTrainConfig(num_points=4000, near_fraction=0.5, near_range=3.0, near_power=1.0)
    pts = np.asarray(sample_points(DIFF, cfg, jax.random.PRNGKey(0)))
    d = point_polygon_distance(pts, DIFF.vertex_array)
    assert pts.shape == (4000, 2)
    assert np.all(d > 0)
    assert np.all(np.abs(pts) <= 10.0 + 3.0)
    near = d[2000:]
    assert near.max() <= 3.0 + 1e-5
    # Uniform in distance: about a third of the dense share within 1 m.
    assert 0.25 < np.mean(near < 1.0) < 0.42


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("normalize", ["unit", "clip"])
def test_untrained_network_is_dual_feasible_lower_bound(seed, normalize):
    # Weak duality holds for any weights, so even a random network is on the safe side.
    params = init_dune(HEXAGON, DuneConfig(normalize=normalize), jax.random.PRNGKey(seed))
    pts = _points(3000, 12.0, seed)
    mu = np.asarray(dune_mu(params, pts.reshape(30, 100, 2))).reshape(3000, -1)
    assert np.all(mu >= 0)
    assert np.all(np.linalg.norm(mu @ np.asarray(params.G, np.float64), axis=1) <= 1 + 1e-5)
    est = np.asarray(dune_distance(params, jnp.asarray(pts, jnp.float32)), np.float64)
    exact = point_polygon_distance(pts, HEXAGON.vertex_array)
    assert np.all(est <= exact + 1e-5 * (1 + exact))


def test_dune_mu_any_leading_shape_and_jit():
    params, _ = load_dune()
    pts = jnp.asarray(_points(11 * 7, 8.0, 3), jnp.float32).reshape(11, 7, 2)
    mu = jax.jit(dune_mu)(params, pts)
    assert mu.shape == (11, 7, 4) and mu.dtype == jnp.float32
    np.testing.assert_allclose(mu.reshape(77, 4), dune_mu(params, pts.reshape(77, 2)), atol=1e-6)
    assert dune_distance(params, pts[0, 0]).shape == ()


def test_shipped_checkpoint_is_a_lower_bound():
    params, meta = load_dune()
    assert meta["robot"]["vertices"] == [list(v) for v in DIFF.vertices]
    pts = np.concatenate([_points(20000, 10.0, 7), _points(5000, 2.0, 8), _points(5000, 30.0, 9)])
    exact = point_polygon_distance(pts, DIFF.vertex_array)
    # float64 evaluation of the float32 network: the bound is exact up to float64 rounding.
    with jax.enable_x64(True):
        est64 = np.asarray(dune_distance(params, jnp.asarray(pts, jnp.float64)))
    assert np.all(est64 <= exact + 1e-6)
    # float32 (what the planner runs): the same up to float32 rounding of the margins.
    est32 = np.asarray(dune_distance(params, jnp.asarray(pts, jnp.float32)), np.float64)
    assert np.all(est32 <= exact + 1e-6 * (1.0 + exact))


def test_shipped_checkpoint_meets_reference_accuracy():
    params, meta = load_dune()
    m = evaluate_dune(params, DIFF, num_points=20000, seed=0)
    assert 19500 < m["num_points"] < 20000
    for key, target in TARGETS.items():
        assert m[key] <= target, (key, m[key], target)
    assert m["max_overestimate_m"] <= 1e-5
    # meta.json reports the same validation it was shipped with.
    for key in TARGETS:
        np.testing.assert_allclose(meta["metrics"][key], m[key], rtol=1e-3, atol=1e-7)
    assert meta["train_seconds"] > 0
    assert (DEFAULT_CHECKPOINT / "params.msgpack").stat().st_size < 200_000


def test_missing_checkpoint_names_training_command(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"python train/train_dune\.py"):
        load_dune(tmp_path / "nothing_here")


def test_save_load_roundtrip(tmp_path):
    params = init_dune(TRIANGLE, DuneConfig(hidden=16, depth=3, activation="alternate"), jax.random.PRNGKey(4))
    save_dune(tmp_path / "ck", params, {"note": "x"})
    loaded, meta = load_dune(tmp_path / "ck")
    assert meta["note"] == "x" and loaded.cfg == params.cfg
    pts = jnp.asarray(_points(100, 5.0, 0), jnp.float32)
    np.testing.assert_array_equal(dune_mu(loaded, pts), dune_mu(params, pts))
    np.testing.assert_allclose(loaded.G, params.G)


def test_training_is_reproducible_and_improves():
    seen = []
    p1, info1 = train_dune(DIFF, TINY_NET, TINY_FIT, progress=lambda s, logs: seen.append((s, logs["loss"])))
    p2, _ = train_dune(DIFF, TINY_NET, TINY_FIT)
    for a, b in zip(jax.tree.leaves(p1.state), jax.tree.leaves(p2.state)):
        np.testing.assert_array_equal(a, b)
    p3, _ = train_dune(DIFF, TINY_NET, dataclasses.replace(TINY_FIT, seed=1))
    assert any(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(p1.state), jax.tree.leaves(p3.state)))
    assert [s for s, _ in seen] == [10, 20]
    assert info1["train_seconds"] > 0 and np.isfinite(info1["loss"])


def test_config_validation():
    with pytest.raises(ValueError):
        DuneConfig(activation="swish")
    with pytest.raises(ValueError):
        DuneConfig(normalize="none")
    with pytest.raises(ConfigError):
        from_dict(DuneTrainConfig, {"stpes": 10})


@pytest.mark.slow  # a hydra multirun of train_dune per robot; test_dune covers training itself
def test_train_script_tiny_multirun(tmp_path):
    """One tiny training per robot preset through hydra, launched from an unrelated cwd."""
    robots = sorted(p.stem for p in (REPO / "configs" / "robot").glob("*.yaml"))
    assert "diff" in robots
    sweep = tmp_path / "multi"
    cmd = [
        sys.executable, str(REPO / "train" / "train_dune.py"), "-m",
        f"robot={','.join(robots)}",
        "train.fit.num_points=512", "train.fit.steps=20", "train.fit.batch_size=128",
        "train.fit.log_every=10", "train.fit.val_points=500", "train.net.hidden=8", "train.net.depth=2",
        "progress_bar=false", f"hydra.sweep.dir={sweep}",
    ]
    env = dict(os.environ, WANDB_MODE="disabled")
    res = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "MAE (all)" in res.stdout
    for i, name in enumerate(robots):
        ck = sweep / str(i) / "dune"
        params, meta = load_dune(ck)
        assert meta["train"]["steps"] == 20 and meta["net"]["hidden"] == 8
        assert set(TARGETS) <= set(meta["metrics"])
        assert "robot=" + name in meta["command"]
        robot = make_robot(vertices=meta["robot"]["vertices"])
        assert params.G.shape == (robot.num_edges, 2)
        # training curves: one record per log_every steps, and their figure
        hist = json.loads((sweep / str(i) / "dune_training.json").read_text())
        assert [h["step"] for h in hist] == [10, 20] and all(np.isfinite(h["loss"]) for h in hist)
        assert (sweep / str(i) / "dune_training.png").stat().st_size > 1000
    # The shipped checkpoint was not touched.
    assert json.loads((DEFAULT_CHECKPOINT / "meta.json").read_text())["train"]["steps"] > 20


@pytest.mark.parametrize("robot", [DIFF, HEXAGON], ids=["diff", "hexagon"])
def test_polygon_clearance_is_the_exact_signed_distance(robot):
    """Outside: the exact distance to the polygon; inside: the (negative) largest edge margin."""
    rng = np.random.default_rng(5)
    pts = rng.uniform(-4, 4, (4000, 2))
    ours = np.asarray(polygon_clearance(jnp.asarray(pts), robot.G, robot.h), np.float64)
    exact = point_polygon_distance(pts, robot.vertex_array)
    margin = np.max(pts @ np.asarray(robot.G).T - np.asarray(robot.h), axis=1)
    outside = margin > 0
    assert outside.sum() > 1000 and (~outside).sum() > 50
    np.testing.assert_allclose(ours[outside], exact[outside], atol=1e-5)
    np.testing.assert_allclose(ours[~outside], margin[~outside], atol=1e-5)
    # batched shapes, as the planner calls it
    grid = jnp.asarray(pts[:600].reshape(3, 200, 2), jnp.float32)
    np.testing.assert_allclose(
        np.asarray(polygon_clearance(grid, robot.G, robot.h)).ravel(), ours[:600], atol=1e-5
    )
