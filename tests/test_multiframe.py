"""Multi-frame set: sources, weights, union vs time-indexed step indices, no recompiles, batching,
and the MfNeuPAN controller on a tiny closed loop."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfneupan_jax import multiframe as MF
from mfneupan_jax import perception as P
from mfneupan_jax import prediction as Q

_pp = jax.jit(MF.perceive_predict, static_argnums=(0, 1, 2))


def _blob(centre, rng, n=10, r=0.3):
    a = np.linspace(0, 2 * np.pi, n, endpoint=False) + rng.uniform(0, 0.1)
    return np.asarray(centre)[None] + r * np.stack([np.cos(a), np.sin(a)], 1)


def _pad(pts, N=128):
    out = np.zeros((N, 2), np.float32)
    out[: len(pts)] = pts
    return jnp.asarray(out), jnp.asarray(np.arange(N) < len(pts))


def _run(mcfg, qcfg=Q.PredictionConfig(), frames=25):
    pcfg = P.PerceptionConfig()
    rng = np.random.default_rng(0)
    state, key = P.init_state(pcfg), jax.random.PRNGKey(0)
    for k in range(frames):
        moving = _blob([3.0 + 0.1 * k, 1.0], rng)  # 1 m/s along +x
        static = _blob([4.0, -2.0], rng)
        cloud, m = _pad(np.concatenate([moving, static]))
        state, key, mf, per, pred = _pp(pcfg, qcfg, mcfg, state, key, cloud, m, jnp.zeros(3))
    return jax.tree.map(np.asarray, (mf, per, pred))


def test_union_set_has_current_and_virtual_points_with_weights():
    mcfg = MF.MultiFrameConfig(mode="union", max_points=400, weight_beta=0.5)
    mf, per, pred = _run(mcfg)
    m = mf.mask
    src, w, sidx = mf.source[m], mf.weights[m], mf.step_index[m]
    assert np.all(sidx == -1)  # union: every point constrains every step
    n_cur = int(per.mask.sum())
    assert (src == 0).sum() == n_cur
    virt = src == 2
    assert virt.sum() == int(pred.mask.sum()) > 0
    # virtual points lie ahead of the moving obstacle (x grows), weights 1 + beta |v| ~ 1.5
    assert mf.points[m][virt][:, 0].min() > 5.0
    np.testing.assert_allclose(w[virt], 1.5, atol=0.08)
    cur_pts = mf.points[m][src == 0]
    static_w = w[src == 0][cur_pts[:, 1] < -1.0]
    np.testing.assert_array_equal(static_w, 1.0)
    assert int(mf.num_candidates) == m.sum()


def test_time_indexed_steps_and_horizon_cut():
    mcfg = MF.MultiFrameConfig(mode="time_indexed", max_points=400, horizon=10)
    mf, per, pred = _run(mcfg, Q.PredictionConfig(mode="constant_velocity"))
    m = mf.mask
    src, sidx, pts = mf.source[m], mf.step_index[m], mf.points[m]
    virt = src == 2
    assert set(np.unique(sidx[virt])) == set(range(1, 11))  # steps beyond the horizon dropped
    # current points of the moving obstacle (prediction sources) constrain the current pose only
    # (step 0), the static blob every step
    cur = src == 0
    moving_cur = cur & (pts[:, 1] > 0.0)
    assert moving_cur.any() and np.all(sidx[moving_cur] == 0)
    assert np.all(sidx[cur & (pts[:, 1] < -1.0)] == -1)
    # the constant-velocity point of step j sits j*dt*v ahead of its source: x advances by ~0.1 j
    srcx = per.points[per.mask & (np.linalg.norm(per.velocities, axis=1) > 0.3)][:, 0]
    for j in (1, 5, 10):
        xs = pts[virt & (sidx == j)][:, 0]
        np.testing.assert_allclose(xs.mean(), srcx.mean() + 0.1 * j, atol=0.08)


def test_planner_step_index_zero_constrains_only_the_current_pose():
    """Planner convention used by ``time_indexed``: step index 0 = the clearance at the current
    pose, no NRMP step (the plan equals the plan without the points)."""
    from mfneupan_jax import planner as pl
    from mfneupan_jax.dune import load_dune

    cfg = pl.PlannerConfig()
    params = pl.PlannerParams(pl.PlannerWeights(), load_dune()[0])
    path = pl.make_path(cfg, [[0, 0, 0], [10, 0, 0]])
    state = pl.init_state(cfg, path, jnp.zeros(3))
    m = cfg.max_input_points
    P = np.zeros((m, 2), np.float32)
    P[:5] = [[3.0, y] for y in (-0.4, -0.2, 0.0, 0.2, 0.4)]
    mask = np.arange(m) < 5

    def run(sidx, msk=mask):
        S = np.full((m,), -1, np.int32)
        S[:5] = sidx
        return pl.step_jit(params, cfg, state, jnp.zeros(3), P, msk, np.zeros((m, 2), np.float32),
                           np.ones((m,), np.float32), S)

    now, every, empty = run(0), run(-1), run(-1, np.zeros(m, bool))
    assert np.isfinite(float(now.min_distance))  # seen at the current pose
    np.testing.assert_allclose(float(now.min_distance), float(every.min_distance), rtol=1e-5)
    assert np.isinf(float(empty.min_distance))
    np.testing.assert_allclose(np.asarray(now.opt_controls), np.asarray(empty.opt_controls), atol=1e-5)
    assert not np.allclose(np.asarray(every.opt_controls), np.asarray(empty.opt_controls), atol=1e-3)
    planner = pl.Planner(cfg)
    planner.set_path(np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]]))
    planner.reset([0.0, 0.0, 0.0])
    planner.step([0, 0, 0], [[3.0, 0.0]], step_index=[0])  # accepted
    with pytest.raises(ValueError, match="step_index"):
        planner.step([0, 0, 0], [[3.0, 0.0]], step_index=[-2])


def test_set_is_capped_to_the_current_then_nearest_points():
    mcfg = MF.MultiFrameConfig(max_points=30)
    mf, per, _ = _run(mcfg)
    assert mf.mask.sum() == 30 and int(mf.num_candidates) > 30
    full, _, _ = _run(MF.MultiFrameConfig(max_points=400))  # same seeds: all candidates
    n_cur = int(per.mask.sum())
    assert 0 < n_cur < 30 and int((mf.source[mf.mask] == 0).sum()) == n_cur  # all measured kept
    others = lambda s: np.sort(np.linalg.norm(s.points[s.mask & (s.source != 0)], axis=1))  # noqa: E731
    # the remaining slots: exactly the nearest history / virtual candidates
    np.testing.assert_allclose(others(mf), others(full)[: 30 - n_cur], rtol=1e-6)


def test_prediction_none_gives_no_virtual_points():
    mf, _, _ = _run(MF.MultiFrameConfig(max_points=400), Q.PredictionConfig(mode="none"))
    assert not np.any(mf.source[mf.mask] == 2)


def test_static_memory_points_join_the_set_as_source_3():
    pcfg = P.PerceptionConfig(history_len=2, memory_len=32)
    qcfg, mcfg = Q.PredictionConfig(mode="none"), MF.MultiFrameConfig(max_points=400)
    rng = np.random.default_rng(3)
    box = _blob([3.0, 0.0], rng)
    state, key = P.init_state(pcfg), jax.random.PRNGKey(0)
    for _ in range(4):
        state, key, mf, per, pred = _pp(pcfg, qcfg, mcfg, state, key, *_pad(box), jnp.zeros(3))
    for _ in range(3):  # turned away: history, then memory
        state, key, mf, per, pred = _pp(pcfg, qcfg, mcfg, state, key, *_pad(np.zeros((0, 2))),
                                        jnp.array([0.0, 0.0, np.pi]))
    mf, per = jax.tree.map(np.asarray, (mf, per))
    mem = mf.mask & (mf.source == 3)
    assert mem.sum() == per.memory_mask.sum() > 0 and not np.any(mf.mask & (mf.source != 3))
    assert np.all(mf.velocities[mem] == 0.0) and np.all(mf.weights[mem] == 1.0)
    assert np.all(mf.step_index[mem] == -1)
    assert np.all(np.linalg.norm(mf.points[mem] - [3.0, 0.0], axis=1) < 0.35)
    off = MF.MultiFrameConfig(max_points=400, use_history=False)
    assert not np.any(np.asarray(MF.assemble(off, qcfg, per, pred, jnp.zeros(3)).mask))
    # memory_calm_radius: a fast point 2.2 m away keeps the memory out; at rest it comes back
    calm = MF.MultiFrameConfig(max_points=400, memory_calm_radius=5.0)
    M = per.mask.shape[0]
    pts, vel, msk = np.zeros((M, 2), np.float32), np.zeros((M, 2), np.float32), np.zeros(M, bool)
    pts[0], vel[0], msk[0] = [2.0, 1.0], [0.8, 0.0], True
    busy = per._replace(points=pts, velocities=vel, mask=msk)
    in_set = lambda p: int(np.sum(np.asarray(  # noqa: E731
        (lambda s: s.mask & (s.source == 3))(MF.assemble(calm, qcfg, p, pred, jnp.zeros(3))))))
    assert in_set(busy) == 0
    assert in_set(busy._replace(velocities=np.zeros_like(vel))) == mem.sum()
    # memory_guard: among movers the memory stays in the set for the guard only (nrmp False)
    guard = MF.MultiFrameConfig(max_points=400, memory_calm_radius=5.0, memory_guard=True)
    for p, for_nrmp in ((busy, False), (busy._replace(velocities=np.zeros_like(vel)), True)):
        s = jax.tree.map(np.asarray, MF.assemble(guard, qcfg, p, pred, jnp.zeros(3)))
        in_mem = s.mask & (s.source == 3)
        assert in_mem.sum() == mem.sum() and np.all(s.nrmp[in_mem] == for_nrmp)
        assert np.all(s.nrmp[s.mask & (s.source != 3)]) and not np.any(s.nrmp[~s.mask])


def test_coasting_points_join_the_set_as_source_4_with_their_velocities():
    pcfg = P.PerceptionConfig(history_len=2, coast_len=32, process_noise=0.5)
    qcfg, mcfg = Q.PredictionConfig(mode="none"), MF.MultiFrameConfig(max_points=400)
    rng = np.random.default_rng(4)
    state, key = P.init_state(pcfg), jax.random.PRNGKey(0)
    for k in range(20):  # 1 m/s along x
        state, key, mf, per, pred = _pp(pcfg, qcfg, mcfg, state, key,
                                        *_pad(_blob([2.0 + 0.1 * k, 0.5], rng)), jnp.zeros(3))
    for _ in range(4):  # turned away: history, then coasting
        state, key, mf, per, pred = _pp(pcfg, qcfg, mcfg, state, key, *_pad(np.zeros((0, 2))),
                                        jnp.array([0.0, 0.0, np.pi]))
    mf, per = jax.tree.map(np.asarray, (mf, per))
    co = mf.mask & (mf.source == 4)
    assert co.sum() == per.coast_mask.sum() > 0 and not np.any(mf.mask & (mf.source != 4))
    speed = np.linalg.norm(mf.velocities[co], axis=1)
    assert np.all(speed > 0.3) and np.all(mf.nrmp[co]) and np.all(mf.step_index[co] == -1)
    np.testing.assert_allclose(mf.weights[co], 1.0 + mcfg.weight_beta * speed, rtol=1e-5)
    off = MF.MultiFrameConfig(max_points=400, use_history=False)
    assert not np.any(np.asarray(MF.assemble(off, qcfg, per, pred, jnp.zeros(3)).mask))
    # coast_guard: the same points, for the guard's look-ahead only
    g = jax.tree.map(np.asarray, MF.assemble(MF.MultiFrameConfig(max_points=400, coast_guard=True),
                                             qcfg, per, pred, jnp.zeros(3)))
    np.testing.assert_array_equal(g.mask, mf.mask)
    np.testing.assert_array_equal(g.points, mf.points)
    assert not np.any(g.nrmp[co])


def test_no_recompile_and_vmap():
    # the configs of the union test: its compiled program (the module's jitted _pp)
    pcfg, qcfg, mcfg = P.PerceptionConfig(), Q.PredictionConfig(), MF.MultiFrameConfig(max_points=400)
    f = _pp
    rng = np.random.default_rng(1)
    state, key = P.init_state(pcfg), jax.random.PRNGKey(0)
    sizes = []
    for n in (0, 3, 50, 128):
        cloud, m = _pad(rng.uniform(-5, 5, (n, 2)))
        state, key, *_ = f(pcfg, qcfg, mcfg, state, key, cloud, m, jnp.zeros(3))
        sizes.append(f._cache_size())
    assert len(set(sizes)) == 1
    B = 64
    clouds = jnp.asarray(rng.uniform(-5, 5, (B, 128, 2)).astype(np.float32))
    masks = jnp.asarray(rng.random((B, 128)) < 0.5)
    states = jax.vmap(lambda _: P.init_state(pcfg))(jnp.arange(B))
    keys = jax.random.split(jax.random.PRNGKey(0), B)
    vf = jax.jit(jax.vmap(MF.perceive_predict, in_axes=(None, None, None, 0, 0, 0, 0, None)),
                 static_argnums=(0, 1, 2))
    _, _, mf, _, _ = vf(pcfg, qcfg, mcfg, states, keys, clouds, masks, jnp.zeros(3))
    assert mf.points.shape == (B, mcfg.max_points, 2)


def test_config_validation():
    with pytest.raises(ValueError):
        MF.MultiFrameConfig(mode="both")
    with pytest.raises(ValueError):
        MF.MultiFrameConfig(max_points=0)
    from mfneupan_jax.planner import Planner

    with pytest.raises(ValueError, match="coast_guard needs coasting movers"):
        MF.MfNeuPAN(Planner(), multiframe=MF.MultiFrameConfig(coast_guard=True))


@pytest.mark.slow  # a benchmark's smoke run (the perception it times is tested above)
def test_bench_perception_runs():
    r = MF.bench_perception(repeats=5, kind="scan")
    assert {"median", "p95"} <= set(r) and r["median"] > 0
    both = MF.bench_perception(repeats=2, warmup=1)
    assert set(both) == {"perception_ms", "perception_3d_ms"}


@pytest.mark.slow
def test_mfneupan_closed_loop_passes_a_moving_obstacle():
    """A straight route with an obstacle crossing it: the controller uses raw points only."""
    pytest.importorskip("flax")
    from mfneupan_jax.planner import Planner

    planner = Planner()
    ctrl = MF.MfNeuPAN(planner)
    ctrl.set_path(np.array([[0.0, 0.0, 0.0], [16.0, 0.0, 0.0]]))
    ctrl.reset([0.0, 0.0, 0.0])
    pose = np.array([0.0, 0.0, 0.0])
    rng = np.random.default_rng(0)
    angles = np.linspace(-np.pi / 2, np.pi / 2, 100)
    min_gap = np.inf
    for t in range(120):
        c = np.array([9.0, -4.0 + 0.6 * t * 0.1])  # obstacle radius 0.5 crossing at 0.6 m/s
        d = np.stack([np.cos(pose[2] + angles), np.sin(pose[2] + angles)], 1)
        rel = c - pose[:2]
        proj = d @ rel
        disc = proj**2 - (rel @ rel - 0.25)
        r = np.where((disc > 0) & (proj > 0), proj - np.sqrt(np.maximum(disc, 0)), np.inf)
        pts = pose[:2] + r[np.isfinite(r) & (r < 10), None] * d[np.isfinite(r) & (r < 10)]
        out, diag = ctrl.step(pose, pts + rng.normal(0, 0.01, pts.shape))
        v, w = np.asarray(out.action, np.float64)
        pose = pose + 0.1 * np.array([v * np.cos(pose[2]), v * np.sin(pose[2]), w])
        # robot half extents 0.8 x 1.0: gap between the robot's circumcircle-free box and the disc
        min_gap = min(min_gap, np.linalg.norm(pose[:2] - c) - 0.5)
        if np.linalg.norm(pose[:2] - [16.0, 0.0]) < 0.2:
            break
    assert np.linalg.norm(pose[:2] - [16.0, 0.0]) < 0.5
    assert min_gap > 0.8  # never closer than the robot's half length
    assert diag["counters"]["n_tracks"] >= 0


@pytest.mark.parametrize("mode", ["gmm", "gmm_real", "constant_velocity", "none"])
def test_run_irsim_prediction_override_composes(mode):
    """``planner=mfneupan prediction=<mode>`` (the issue's form) selects planner.prediction; the
    nested form still works and planner=neupan gets no prediction key."""
    import pathlib

    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    configs = pathlib.Path(__file__).resolve().parents[1] / "configs"

    def cfg(*overrides):
        with initialize_config_dir(config_dir=str(configs), version_base=None):
            return OmegaConf.to_container(compose("run_irsim", list(overrides)), resolve=True)

    expect = {"gmm_real": "gmm"}.get(mode, mode)
    c = cfg("planner=mfneupan", f"prediction={mode}")
    assert c["planner"]["prediction"]["mode"] == expect
    if mode == "gmm_real":
        assert c["planner"]["prediction"]["means"] == [0.0, 0.05, 0.1]
    nested = cfg("planner=mfneupan", f"prediction@planner.prediction={mode}")
    assert nested["planner"]["prediction"]["mode"] == expect
    assert cfg("planner=mfneupan")["planner"]["prediction"]["mode"] == "none"  # the default
    assert "prediction" not in cfg("planner=neupan", f"prediction={mode}")["planner"]


def test_oracle_controller_feeds_true_velocities_and_registry():
    """``planner=mfneupan_gtvel`` asks for true velocities and hands them to perception; the
    config equals planner/mfneupan's; mismatched velocity arrays raise."""
    pytest.importorskip("flax")
    import pathlib
    from types import SimpleNamespace

    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from mfneupan_jax import sim as ie

    configs = pathlib.Path(__file__).resolve().parents[1] / "configs"
    with initialize_config_dir(config_dir=str(configs), version_base=None):
        a = OmegaConf.to_container(compose("run_irsim", ["planner=mfneupan"]), resolve=True)
        b = OmegaConf.to_container(compose("run_irsim", ["planner=mfneupan_gtvel"]), resolve=True)
    assert a["planner"] == b["planner"]
    ctrl = ie.make_controller("mfneupan_gtvel", b["planner"], b["robot"])
    plain = ie.make_controller("mfneupan", a["planner"], a["robot"])
    assert ctrl.uses_true_velocities and not plain.uses_true_velocities
    route = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    ctrl.reset(np.zeros(3), route, "line", 1.0)
    rng = np.random.default_rng(0)
    pts = np.concatenate([_blob([4.0, 1.5], rng), _blob([6.0, -1.5], rng)])
    vel = np.tile([0.7, -0.2], (len(pts), 1))
    obs = SimpleNamespace(pose=np.zeros(3), points=pts, velocities=vel, step_index=0, dt=0.1)
    r_gt = ctrl.act(obs)
    np.testing.assert_allclose(r_gt.extra["point_velocities"], vel, atol=1e-6)
    # (perception's first frame estimates no velocity: test_perception's two-obstacle test)
    with pytest.raises(ValueError, match="true_velocities"):
        ctrl.mf.step(np.zeros(3), pts, true_velocities=vel[:-1])


@pytest.mark.slow  # an evaluation-only comparison; compiles a full MfNeuPAN step and two perceptions
def test_shadow_perception_watches_the_same_scans():
    """A shadow with the planner's own perception config reproduces the planner's estimates
    exactly; one with overrides runs on the same scans; bad overrides fail loudly."""
    pytest.importorskip("flax")
    import pathlib
    from types import SimpleNamespace

    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from mfneupan_jax.config import ConfigError
    from mfneupan_jax import sim as ie

    configs = pathlib.Path(__file__).resolve().parents[1] / "configs"
    with initialize_config_dir(config_dir=str(configs), version_base=None):
        a = OmegaConf.to_container(compose("run_irsim", ["planner=mfneupan"]), resolve=True)
    ctrl = ie.make_controller("mfneupan", a["planner"], a["robot"])
    ctrl.add_shadow_perception("same", {})
    ctrl.add_shadow_perception("no_icp", {"icp_iterations": 0})
    assert ctrl.shadows["no_icp"].cfg.icp_iterations == 0
    assert ctrl.shadows["same"].cfg == ctrl.mf.perception_cfg
    with pytest.raises(ConfigError, match="shadow_perception.bad.*unknown key"):
        ctrl.add_shadow_perception("bad", {"no_such_key": 1})
    with pytest.raises(ConfigError, match="mapping"):
        ctrl.add_shadow_perception("bad", 3)
    route = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    rng = np.random.default_rng(0)
    for episode in range(2):  # reset() restarts the shadows too
        ctrl.reset(np.zeros(3), route, "line", 1.0)
        pose = np.zeros(3)
        for k in range(12):
            pts = np.concatenate([_blob([5.0 + 0.1 * k, 1.5], rng), _blob([6.0, -1.5 + 0.08 * k], rng)])
            obs = SimpleNamespace(pose=pose, points=pts, velocities=None, step_index=k, dt=0.1)
            res = ctrl.act(obs)
            sh = ctrl.shadow_estimates(obs)
            np.testing.assert_array_equal(sh["same"][0], res.extra["point_velocities"])
            np.testing.assert_array_equal(sh["same"][1], res.extra["point_track_ids"])
            assert sh["no_icp"][0].shape == (len(pts), 2) and sh["no_icp"][1].shape == (len(pts),)
            pose = pose + [0.05, 0.0, 0.0]
        assert np.abs(sh["same"][0]).max() > 0.5  # moving blobs were estimated as moving
        assert set(sh["same"][1]) == {0, 1}  # ids restart with the episode


def test_unseen_guard_takes_the_perception_view():
    """``planner=mfneupan``'s guard_unseen_* view comes from its perception config unless set."""
    pytest.importorskip("flax")
    import pathlib

    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    configs = pathlib.Path(__file__).resolve().parents[1] / "configs"
    over = ["planner=mfneupan", "planner.guard_unseen_speed=1.0",
            "planner.perception.fov_half_angle=3.0", "planner.perception.fov_range=7.0",
            "planner.perception.sensor_offset=[0.2,0.1,0.5]", "planner.perception.sensor_yaw=0.3"]
    with initialize_config_dir(config_dir=str(configs), version_base=None):
        c = OmegaConf.to_container(compose("run_irsim", over), resolve=True)
    mf = MF.MfNeuPAN.from_dict(c["planner"], c["robot"])
    pc = mf.planner.cfg
    assert pc.guard_unseen_speed == 1.0
    assert pc.guard_unseen_fov_half_angle == 3.0 and pc.guard_unseen_fov_range == 7.0
    assert tuple(pc.guard_unseen_sensor) == (0.2, 0.1, 0.3)
    mine = MF.MfNeuPAN.from_dict(dict(c["planner"], guard_unseen_fov_range=4.0), c["robot"])
    assert mine.planner.cfg.guard_unseen_fov_range == 4.0


def test_memory_points_enter_only_in_a_calm_scene():
    """``memory_calm_radius``: the static memory's points join the set while no current or
    history point faster than ``memory_calm_speed`` is within the radius; a fast point near
    keeps them out, a fast point far or a slow one does not; radius 0: always in."""
    PerceptionOutput = P.PerceptionOutput

    def per(cur_vel, cur_pt=(3.0, 0.0)):
        fields = dict.fromkeys(PerceptionOutput._fields)
        fields.update(
            points=jnp.array([cur_pt], jnp.float32), velocities=jnp.array([cur_vel], jnp.float32),
            mask=jnp.ones((1,), bool), history_points=jnp.zeros((0, 2), jnp.float32),
            history_velocities=jnp.zeros((0, 2), jnp.float32), history_mask=jnp.zeros((0,), bool),
            memory_points=jnp.array([[-2.0, 0.0], [-2.0, 1.0]], jnp.float32),
            memory_mask=jnp.array([True, False]))
        return PerceptionOutput(**fields)

    pose = jnp.zeros(3)
    cfg = MF.MultiFrameConfig(memory_calm_radius=5.0, memory_calm_speed=0.3)
    assert bool(MF.memory_calm(cfg, per((0.2, 0.0)), pose))
    assert not bool(MF.memory_calm(cfg, per((0.5, 0.0)), pose))
    assert bool(MF.memory_calm(cfg, per((0.5, 0.0), cur_pt=(8.0, 0.0)), pose))
    # memory_gate="point": the radius around each memory point ((-2, 0); the second is masked)
    loc = MF.MultiFrameConfig(memory_calm_radius=2.0, memory_gate="point")
    assert np.asarray(MF.memory_calm(loc, per((0.5, 0.0)), pose)).tolist() == [True, True]
    assert np.asarray(MF.memory_calm(loc, per((0.5, 0.0), cur_pt=(-1.0, 0.5)), pose))[0] == False  # noqa: E712
    assert np.asarray(MF.memory_calm(loc, per((0.2, 0.0), cur_pt=(-1.0, 0.5)), pose))[0] == True  # noqa: E712
    with pytest.raises(ValueError, match="memory_guard"):
        MF.MultiFrameConfig(memory_guard=True)
    with pytest.raises(ValueError, match="memory_gate"):
        MF.MultiFrameConfig(memory_gate="scene")
    with pytest.raises(ValueError, match="memory_calm"):
        MF.MultiFrameConfig(memory_calm_radius=-1.0)


def test_tentative_points_are_kept_from_the_reroute_until_their_track_is_confirmed():
    """A new cluster's points are ``point_tentative`` (reported at zero velocity) for the first
    ``min_hits - 1`` frames; with ``reroute_tentative=False`` the set marks them not for the grid
    re-route (``reroute`` False) while they stay in the set for NRMP; once the track is confirmed
    they are re-route candidates again. The default keeps every point a candidate."""
    pcfg = P.PerceptionConfig(min_hits=3)
    qcfg = Q.PredictionConfig(mode="none")
    off = MF.MultiFrameConfig(max_points=400, reroute_tentative=False)
    box = _blob([3.0, 0.0], np.random.default_rng(5))
    state, key = P.init_state(pcfg), jax.random.PRNGKey(0)
    seen = []
    for _ in range(4):
        state, key, mf, per, _ = _pp(pcfg, qcfg, off, state, key, *_pad(box), jnp.zeros(3))
        mf, per = jax.tree.map(np.asarray, (mf, per))
        cur = mf.mask & (mf.source == 0)
        assert cur.sum() == len(box) and np.all(mf.nrmp[cur])
        assert np.all(per.point_tentative[per.mask] == per.point_tentative[per.mask][0])
        seen.append((bool(per.point_tentative[per.mask][0]), bool(np.all(mf.reroute[cur])),
                     bool(np.any(mf.reroute[cur]))))
    assert seen == [(True, False, False), (True, False, False), (False, True, True),
                    (False, True, True)]
    on = MF.MultiFrameConfig(max_points=400)
    state, key = P.init_state(pcfg), jax.random.PRNGKey(0)
    state, key, mf, per, _ = _pp(pcfg, qcfg, on, state, key, *_pad(box), jnp.zeros(3))
    assert bool(np.all(np.asarray(per.point_tentative)[np.asarray(per.mask)]))
    assert bool(np.all(np.asarray(mf.reroute)[np.asarray(mf.mask)]))
    assert not np.any(np.asarray(mf.reroute)[~np.asarray(mf.mask)])
