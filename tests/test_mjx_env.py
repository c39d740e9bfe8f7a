"""MJX rollouts and weight tuning: lidar, kinematics and clearance against closed forms, the
rollout's gradient against finite differences, the smoothed-gradient estimator against analytic
smoothed objectives, and the tuning entry point end to end."""

import dataclasses
import json
import math
import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfneupan_jax import planner as P
from mfneupan_jax.dune import load_dune
from mfneupan_jax.robot import make_robot, point_polygon_distance
from mfneupan_jax.sim import mjx_env as M
from mfneupan_jax.tuning import TuneConfig, log_weights, smoothed_gradient, with_log_weights

ROOT = pathlib.Path(__file__).resolve().parents[1]
ROBOT = make_robot(length=1.6, width=2.0)


@pytest.fixture(scope="module")
def dune():
    return load_dune(None)[0]


def _planner_cfg(**kw):
    return P.PlannerConfig(pan_early_exit=False, **kw)


def _ray_disc(origin, direction, centre, r):
    """Smallest t >= 0 with |origin + t d - centre| = r (unit d), or inf."""
    oc = origin - centre
    b = oc @ direction
    c = oc @ oc - r * r
    disc = b * b - c
    if disc < 0:
        return math.inf
    t = -b - math.sqrt(disc)
    return t if t >= 0 else math.inf


def test_lidar_matches_ray_disc_intersection():
    cfg = M.MjxSceneConfig(num_obstacles=3, obstacle_radius=0.6, lidar_beams=61, lidar_range_max=8.0)
    env = M.make_env(cfg, ROBOT)
    from mujoco import mjx

    scene = M.Scene(
        obstacle_pos=jnp.array([[4.0, 1.0], [2.0, -3.0], [20.0, 0.0]], jnp.float32),
        obstacle_vel=jnp.zeros((3, 2), jnp.float32),
        active=jnp.array([True, True, True]),
    )
    pose = jnp.array([0.5, -0.5, 0.3], jnp.float32)
    # one program (op by op, make_data and the placement compile dozens of small ones)
    points, hit, obstacle = jax.jit(lambda p: M.lidar_scan(
        env, M._place(env, mjx.make_data(env.model), M.obstacle_positions(scene, 0, cfg.dt)), p))(pose)
    centres = np.asarray(scene.obstacle_pos, np.float64)
    o = np.asarray(pose[:2], np.float64)
    n_hits = 0
    for i, a in enumerate(cfg.beam_angles):
        d = np.array([math.cos(0.3 + a), math.sin(0.3 + a)])
        ts = [_ray_disc(o, d, c, cfg.obstacle_radius) for c in centres]
        t = min(ts)
        expect_hit = t <= cfg.lidar_range_max
        assert bool(hit[i]) == expect_hit, i
        if expect_hit:
            n_hits += 1
            np.testing.assert_allclose(points[i], o + t * d, atol=2e-4)
            assert int(obstacle[i]) == int(np.argmin(ts))
        else:
            assert int(obstacle[i]) == -1
    assert n_hits >= 6  # both near obstacles are seen; the one 20 m away is out of range


def test_clearance_matches_polygon_distance_reference():
    rng = np.random.default_rng(0)
    for _ in range(20):
        pose = np.array([*rng.uniform(-3, 3, 2), rng.uniform(-math.pi, math.pi)])
        centres = rng.uniform(-5, 5, (4, 2))
        active = rng.uniform(size=4) < 0.8
        active[0] = True
        got = float(M.clearance(ROBOT, jnp.asarray(pose, jnp.float32), jnp.asarray(centres, jnp.float32),
                                0.4, jnp.asarray(active)))
        c, s = math.cos(pose[2]), math.sin(pose[2])
        local = (centres - pose[:2]) @ np.array([[c, -s], [s, c]])
        ref = point_polygon_distance(local, ROBOT.vertex_array) - 0.4
        outside = ref > -0.4  # the reference is 0 inside; compare where a centre is outside
        want = np.min(np.where(active, ref, np.inf))
        if np.all(outside[active]):
            assert got == pytest.approx(want, abs=2e-5)
        else:
            assert got <= -0.4 + 1e-5
    assert float(M.clearance(ROBOT, jnp.zeros(3), jnp.ones((2, 2)), 0.4, jnp.zeros(2, bool))) == math.inf


def test_random_scenes_cross_the_route_and_keep_the_start_clear():
    cfg = M.MjxSceneConfig(num_obstacles=8, route_length=20.0, robot_speed=4.0)
    s = M.random_scenes(jax.random.PRNGKey(3), cfg, 64, ROBOT)
    pos, vel, active = (np.asarray(x) for x in s)
    assert pos.shape == (64, 8, 2) and vel.shape == (64, 8, 2) and active.shape == (64, 8)
    speed = np.linalg.norm(vel, axis=-1)
    moving = speed > 0
    assert 0.6 < moving.mean() < 0.9  # static_fraction 0.25
    assert np.all((speed[moving] >= cfg.speed_min - 1e-5) & (speed[moving] <= cfg.speed_max + 1e-5))
    # movers reach y = 0 at a crossing point on the route, within the time window
    t_c = -pos[..., 1] / np.where(moving, vel[..., 1], 1.0)
    x_c = pos[..., 0] + t_c * vel[..., 0]
    m = moving & (np.abs(vel[..., 1]) > 1e-3)
    assert np.all((x_c[m] > 0.25 * 20 - 1e-3) & (x_c[m] < 0.9 * 20 + 1e-3))
    assert np.all((t_c[m] >= 0.8 * x_c[m] / 4.0 - 1e-3) & (t_c[m] <= 1.5 * x_c[m] / 4.0 + 1e-3))
    assert np.all(np.abs(pos[~moving][..., 1]) <= 1.0)
    clear = ROBOT.circumradius + cfg.obstacle_radius + 0.5
    assert np.all(np.linalg.norm(pos, axis=-1)[active] > clear)


def test_turning_movers_change_course_and_move_by_their_velocities():
    base = M.MjxSceneConfig(num_obstacles=6, steps=50)
    cfg = M.MjxSceneConfig(num_obstacles=6, steps=50, turn_rate=2.0, turn_angle=1.0)
    key = jax.random.PRNGKey(5)
    s0, s = M.random_scenes(key, base, 32, ROBOT), M.random_scenes(key, cfg, 32, ROBOT)
    np.testing.assert_array_equal(np.asarray(s.obstacle_pos), np.asarray(s0.obstacle_pos))
    vel = np.asarray(s.obstacle_vel)
    assert vel.shape == (32, 50, 6, 2)
    np.testing.assert_allclose(vel[:, 0], np.asarray(s0.obstacle_vel), atol=1e-6)  # until a turn
    speed = np.linalg.norm(vel, axis=-1)
    static = np.linalg.norm(np.asarray(s0.obstacle_vel), axis=-1) == 0
    assert np.all(speed[np.broadcast_to(static[:, None], speed.shape)] == 0)
    moving = np.broadcast_to(~static[:, None], speed.shape)
    assert np.all((speed[moving] > cfg.speed_min - 1e-5) & (speed[moving] < cfg.speed_max + 1e-5))
    heading = np.arctan2(vel[..., 1], vel[..., 0])
    dh = np.abs(np.angle(np.exp(1j * np.diff(heading, axis=1))))
    changed = (dh > 1e-5)[~static[:, None].repeat(49, 1)]
    assert changed.mean() == pytest.approx(cfg.turn_rate * cfg.dt, abs=0.03)  # 0.2 per step
    assert dh[np.broadcast_to(~static[:, None], dh.shape)].max() <= cfg.turn_angle + 1e-4
    one = jax.tree.map(lambda a: a[0], s)
    positions = jax.jit(lambda t: M.obstacle_positions(one, t, cfg.dt))
    for t in (0, 1, 17, 49, 50, 53):  # positions integrate the per-step velocities
        got = np.asarray(positions(t))
        want = np.asarray(one.obstacle_pos) + cfg.dt * (vel[0, :t].sum(0) + max(t - 50, 0) * vel[0, -1])
        act = np.asarray(one.active)
        np.testing.assert_allclose(got[act], want[act], atol=1e-4)
        np.testing.assert_allclose(M.obstacle_velocities(one, t), vel[0, min(t, 49)])
    with pytest.raises(ValueError, match="turn_rate"):
        M.MjxSceneConfig(turn_rate=-1.0)


def test_episode_metrics_hand_case():
    cfg = M.MjxSceneConfig(steps=4, dt=0.1)
    poses = jnp.array([[[1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0], [4.0, 0, 0]],
                       [[1.0, 0, 0], [1.0, 1, 0], [1.0, 2, 0], [1.0, 3, 0]]])
    rec = M.Rollout(
        poses=poses, actions=jnp.zeros((2, 4, 2)),
        clearance=jnp.array([[1.0, 0.5, 0.3, 0.2], [1.0, -0.1, 0.5, 0.5]]),
        dist_to_goal=jnp.zeros((2, 4)),
        arrived=jnp.array([[False, False, True, True], [False, False, False, True]]),
        num_points=jnp.zeros((2, 4), jnp.int32),
        velocity_sq_error=jnp.array([[0.0, 0.5, 0.5, 0.0], [0.0, 0.0, 0.0, 0.0]]),
        velocity_count=jnp.array([[0, 1, 1, 2], [0, 0, 0, 0]], jnp.int32),
    )
    m = M.episode_metrics(rec, cfg)
    np.testing.assert_allclose(m["velocity_rmse"][0], 0.5)  # sqrt(1 / 4)
    assert np.isnan(m["velocity_rmse"][1])  # no perceived points
    assert m["success"].tolist() == [True, False]
    assert m["collision"].tolist() == [False, True]
    np.testing.assert_allclose(m["time_s"][0], 0.2)
    np.testing.assert_allclose(m["time_s"][1], 0.3)  # it arrives, after the collision
    np.testing.assert_allclose(m["path_m"], [2.0, 2.0])  # start -> 1 -> 2; start -> (1,0) -> (1,1)
    np.testing.assert_allclose(m["min_clearance_m"], [0.2, -0.1])


def test_rollout_follows_unicycle_kinematics_and_stays_finite(dune):
    cfg = M.MjxSceneConfig(num_obstacles=2, steps=20)
    env = M.make_env(cfg, ROBOT)
    pcfg = _planner_cfg()
    path = P.make_path(pcfg, np.array([[0, 0, 0], [cfg.route_length, 0, 0]]))
    params = P.PlannerParams(weights=P.PlannerWeights(), dune=dune)
    scenes = M.random_scenes(jax.random.PRNGKey(1), cfg, 3, ROBOT)
    # a fourth scene: a fast mover rams the robot from behind, where the lidar does not see
    ram = M.Scene(obstacle_pos=jnp.array([[-3.5, 0.0], [0.0, 0.0]]),
                  obstacle_vel=jnp.array([[8.0, 0.0], [0.0, 0.0]]), active=jnp.array([True, False]))
    scenes = jax.tree.map(lambda a, b: jnp.concatenate([a, b[None]]), scenes, ram)
    run = jax.jit(jax.vmap(lambda p, s: M.rollout(p, pcfg, env, s, path), in_axes=(None, 0)))
    rec = run(params, scenes)
    assert rec.poses.shape == (4, 20, 3) and rec.actions.shape == (4, 20, 2)
    # other seeds and other weights: the same compiled rollout (what the tuner relies on)
    other = M.random_scenes(jax.random.PRNGKey(2), cfg, 4, ROBOT)
    heavier = params._replace(weights=params.weights._replace(rho_1=800.0, eta=10.0))
    assert not np.allclose(np.asarray(run(heavier, other).poses), np.asarray(rec.poses))
    assert run._cache_size() == 1
    clr = np.asarray(rec.clearance[3])
    hit = int(np.argmax(clr < 0))
    assert clr[hit] < 0 and hit < 15  # it was hit, and then stood still (IR-SIM's stop mode)
    np.testing.assert_array_equal(np.asarray(rec.actions[3, hit + 1:]), 0.0)
    np.testing.assert_allclose(rec.poses[3, hit:], np.broadcast_to(rec.poses[3, hit], (20 - hit, 3)))
    assert bool(M.episode_metrics(rec, cfg)["collision"][3])
    for b in range(4):  # MJX's Euler step of the planar base is the unicycle's
        s = np.zeros(3)
        for t in range(20):
            v, w = np.asarray(rec.actions[b, t], np.float64)
            s = s + cfg.dt * np.array([v * math.cos(s[2]), v * math.sin(s[2]), w])
            np.testing.assert_allclose(rec.poses[b, t], s, atol=2e-4)
    assert np.all(np.isfinite(np.asarray(rec.clearance)))
    assert float(rec.poses[:3, -1, 0].min()) > 2.0  # it drives along the route
    assert np.asarray(rec.num_points).max() > 0


@pytest.mark.slow  # two planner compilations; the tuner's run uses the fixed loop
def test_fixed_pan_loop_equals_the_early_exit_loop(dune):
    base = P.PlannerConfig()
    path = P.make_path(base, np.array([[0, 0, 0], [10, 0, 0]]))
    params = P.PlannerParams(weights=P.PlannerWeights(), dune=dune)
    pts = jnp.zeros((100, 2)).at[:20].set(jnp.stack([jnp.full(20, 3.0), jnp.linspace(-1, 1, 20)], -1))
    mask = jnp.arange(100) < 20
    pose = jnp.zeros(3)
    outs = []
    for early in (True, False):  # (no polishing: a smaller program, the same loop structure)
        cfg = P.PlannerConfig(pan_early_exit=early, nrmp_polish_steps=0)
        st = P.init_state(cfg, path, pose)
        for _ in range(3):
            out = jax.jit(P.step, static_argnums=1)(params, cfg, st, pose, pts, mask)
            st = out.state
        outs.append(out)
    np.testing.assert_allclose(outs[0].action, outs[1].action, atol=1e-6)
    assert int(outs[0].stats.pan_iterations) == int(outs[1].stats.pan_iterations)
    with pytest.raises(ValueError, match="pan_early_exit"):
        M.check_differentiable(P.PlannerConfig())
    M.check_differentiable(P.PlannerConfig(pan_early_exit=False))


@pytest.mark.slow
def test_rollout_gradient_matches_finite_differences(dune):
    cfg = M.MjxSceneConfig(num_obstacles=1, steps=15)
    env = M.make_env(cfg, ROBOT)
    pcfg = _planner_cfg()
    path = P.make_path(pcfg, np.array([[0, 0, 0], [cfg.route_length, 0, 0]]))
    scene = M.Scene(obstacle_pos=jnp.array([[4.0, 0.8]]), obstacle_vel=jnp.zeros((1, 2)),
                    active=jnp.array([True]))
    params = P.PlannerParams(weights=P.PlannerWeights(), dune=dune)
    loss_cfg = M.LossConfig(safe_distance=1.0)
    names = ("d_max", "eta")
    theta0 = log_weights(params.weights, names)

    def loss(theta):
        p = params._replace(weights=with_log_weights(params.weights, names, theta))
        return M.episode_loss(M.rollout(p, pcfg, env, scene, path), cfg, loss_cfg)[0]

    # one compile serves both: the loss values for the central differences come from the same
    # jitted value_and_grad (a separate jax.jit(loss) would add about 15 s of compile)
    f = jax.jit(jax.value_and_grad(loss))
    grad = np.asarray(f(theta0)[1])
    h = 0.01
    fd = np.array([(f(theta0.at[i].add(h))[0] - f(theta0.at[i].add(-h))[0]) / (2 * h) for i in range(2)])
    assert abs(fd[0]) > 0.5  # d_max drives the clearance here
    np.testing.assert_allclose(grad[0], fd[0], rtol=0.1)
    np.testing.assert_allclose(grad[1], fd[1], rtol=0.3, atol=2e-4)


def test_smoothed_gradient_of_a_quadratic_is_its_gradient():
    c = jnp.array([1.0, -2.0, 0.5])
    loss = lambda th: jnp.sum((th - c[None]) ** 2, -1)  # noqa: E731
    theta = jnp.array([0.3, 0.1, -0.4])
    est = smoothed_gradient(loss, theta, jax.random.PRNGKey(0), sigma=0.2, pairs=20_000)
    np.testing.assert_allclose(est.grad, 2 * (theta - c), rtol=0.03, atol=0.03)
    assert float(est.loss) == pytest.approx(float(loss(theta[None])[0]))
    assert est.perturbed_losses.shape == (40_000,)


def test_smoothed_gradient_of_a_step_is_the_gaussian_density():
    # L = 1[theta > 0] has no useful derivative; L_sigma = Phi(theta / sigma), whose derivative
    # is phi(theta / sigma) / sigma.
    loss = lambda th: (th[:, 0] > 0).astype(jnp.float32)  # noqa: E731
    sigma = 0.5
    for t in (0.0, 0.4):
        est = smoothed_gradient(loss, jnp.array([t]), jax.random.PRNGKey(1), sigma=sigma, pairs=40_000)
        want = math.exp(-0.5 * (t / sigma) ** 2) / math.sqrt(2 * math.pi) / sigma
        assert float(est.grad[0]) == pytest.approx(want, rel=0.05)


def test_tune_config_and_log_weights_validate():
    with pytest.raises(ValueError, match="unknown weight"):
        TuneConfig(names=("rho1",))
    with pytest.raises(ValueError, match="duplicates"):
        TuneConfig(names=("eta", "eta"))
    with pytest.raises(ValueError, match="pairs"):
        TuneConfig(pairs=0)
    w = P.PlannerWeights()
    th = log_weights(w, ("rho_1", "eta"))
    np.testing.assert_allclose(np.exp(th), [400.0, 15.0], rtol=1e-6)
    w2 = with_log_weights(w, ("rho_1",), jnp.log(jnp.array([50.0])))
    assert float(w2.rho_1) == pytest.approx(50.0) and w2.eta == w.eta
    with pytest.raises(ValueError, match="> 0"):
        log_weights(w._replace(d_min=0.0), ("d_min",))
    with pytest.raises(ValueError, match="scalar"):
        log_weights(w._replace(q_s=(0.4, 0.4, 0.1)), ("q_s",))


def test_scene_config_validates():
    with pytest.raises(ValueError, match="num_obstacles"):
        M.MjxSceneConfig(num_obstacles=0)
    with pytest.raises(ValueError, match="speed_min"):
        M.MjxSceneConfig(speed_min=2.0, speed_max=1.0)
    with pytest.raises(ValueError, match="step_time"):
        M.rollout(None, P.PlannerConfig(step_time=0.2, pan_early_exit=False),
                  M.make_env(M.MjxSceneConfig(), ROBOT), None, None)


def test_tune_weights_entry_point_writes_results(tmp_path):
    """Two iterations on two forced host devices (the rollouts sharded over them)."""
    env = dict(os.environ, WANDB_MODE="disabled", XLA_FLAGS="--xla_force_host_platform_device_count=2 "
               "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
    cmd = [sys.executable, str(ROOT / "train" / "tune_weights.py"), "tune.iterations=2", "tune.pairs=1",
           "tune.batch=2", "tune.eval_batch=2", "scene.steps=8", "scene.num_obstacles=2",
           "progress_bar=false", f"hydra.run.dir={tmp_path}"]
    res = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads((tmp_path / "tune_weights.json").read_text())
    assert len(out["history"]) == 2
    assert set(out["tuned_weights"]) == {"rho_1", "eta"}
    assert out["held_out_before"]["episodes"] == 2
    assert len(out["held_out_scenes"]["after"]["success"]) == 2 and "mcnemar_p" in out["held_out_paired"]
    assert all(np.isfinite(h["grad_log_rho_1"]) for h in out["history"])
    for f in ("tune_weights.csv", "tune_weights.png", "tuned_weights.yaml"):
        assert (tmp_path / f).stat().st_size > 0
    assert "held-out scenes" in res.stdout
    assert out["settings"]["planner_velocities"] is True  # single frame: true velocities by default
    assert out["settings"]["multiframe_perception"] is False
    assert out["settings"]["devices"] == 2
    # (unknown weight names: test_tune_config_and_log_weights_validate)


@pytest.mark.slow
def test_tune_weights_entry_point_mfneupan_pathwise(tmp_path):
    """MfNeuPAN with perception in the loop: velocities estimated from the points; jax.grad
    through the loop (perception is behind stop_gradient, its while_loops never see a tangent)."""
    env = dict(os.environ, WANDB_MODE="disabled")
    cmd = [sys.executable, str(ROOT / "train" / "tune_weights.py"), "tune.iterations=1", "tune.pairs=1",
           "tune.batch=2", "tune.eval_batch=2", "scene.steps=8", "scene.num_obstacles=2",
           "progress_bar=false", "planner=mfneupan", "tune.gradient=pathwise",
           f"hydra.run.dir={tmp_path}/mf"]
    mf = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True)
    assert mf.returncode == 0, mf.stderr[-3000:]
    out = json.loads((tmp_path / "mf" / "tune_weights.json").read_text())
    assert out["settings"]["multiframe_perception"] is True
    assert out["settings"]["planner_velocities"] is False
    assert out["held_out_before"]["mean_velocity_rmse"] >= 0
    assert all(np.isfinite(h[f"grad_log_{n}"]) for h in out["history"] for n in ("rho_1", "eta"))
    assert "velocity RMSE" in mf.stdout


# ----------------------------------------------------------------------------- MfNeuPAN in the loop


@pytest.fixture(scope="module")
def mfneupan():
    """MfNeuPAN as ``planner=mfneupan`` composes it (fixed PAN loop, as the tuner runs it)."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from mfneupan_jax.multiframe import MfNeuPAN

    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base=None):
        c = compose("tune_weights", ["planner=mfneupan"])
        planner = OmegaConf.to_container(c.planner, resolve=True)
        robot = OmegaConf.to_container(c.robot, resolve=True)
    return MfNeuPAN.from_dict(dict(planner, pan_early_exit=False), robot)


def _movers_scene():
    return M.Scene(obstacle_pos=jnp.array([[6.0, 3.0], [9.0, -0.8], [4.0, -2.0]], jnp.float32),
                   obstacle_vel=jnp.array([[0.0, -0.8], [0.0, 0.0], [0.5, 0.3]], jnp.float32),
                   active=jnp.array([True, True, True]))


def _replay_through_the_controller(mfneupan, env, cfg, scenes, rec, batch, steps):
    """The loop's perception state, sensor frame and planner call are MfNeuPAN.step's: replaying
    episode ``batch``'s scans through the numpy controller gives the rollout's actions (rounding
    only: the jitted, vmapped scan fuses differently, and the closed loop amplifies rounding
    within ~10 steps, hence a few steps)."""
    from mujoco import mjx

    scene = jax.tree.map(lambda a: a[batch], scenes)
    actions, poses = np.asarray(rec.actions[batch]), np.asarray(rec.poses[batch], np.float64)
    place = jax.jit(lambda d, t: M._place(env, d, M.obstacle_positions(scene, t, cfg.dt)))
    scan = jax.jit(lambda d, pose: M.lidar_scan(env, d, pose)[:2])
    mfneupan.set_path(np.array([[0, 0, 0], [cfg.route_length, 0, 0]]))
    mfneupan.reset(np.zeros(3))
    data = mjx.make_data(env.model)
    pose = np.zeros(3)
    for t in range(steps):
        data = place(data, t)
        pts, hit = scan(data, jnp.asarray(pose, jnp.float32))
        pts, hit = np.asarray(pts, np.float64), np.asarray(hit)
        out, diag = mfneupan.step(pose, pts[hit], frame="world")
        np.testing.assert_allclose(np.asarray(out.action), actions[t], atol=1e-3)
        pose = poses[t]
    assert diag["counters"]["n_tracks"] == int(np.asarray(scene.active).sum())


@pytest.mark.slow
def test_mfneupan_rollout_tracks_movers_replays_through_the_controller_and_the_oracle_is_exact(mfneupan):
    cfg = M.MjxSceneConfig(num_obstacles=3, steps=30)
    env = M.make_env(cfg, mfneupan.planner.robot)
    pcfg, spec = mfneupan.planner.cfg, M.MultiFrameSpec.of(mfneupan)
    path = P.make_path(pcfg, np.array([[0, 0, 0], [cfg.route_length, 0, 0]]))
    one = M.Scene(obstacle_pos=jnp.array([[9.0, 4.0], [0.0, 0.0], [0.0, 0.0]], jnp.float32),
                  obstacle_vel=jnp.array([[0.0, -0.6], [0.0, 0.0], [0.0, 0.0]], jnp.float32),
                  active=jnp.array([True, False, False]))
    scenes = jax.tree.map(lambda a, b: jnp.stack([a, b]), one, _movers_scene())

    def run(oracle):
        f = lambda s: M.rollout(mfneupan.planner.params, pcfg, env, s, path,  # noqa: E731
                                planner_velocities=oracle, multiframe=spec)
        return jax.jit(jax.vmap(f))(scenes)

    rec = run(False)
    _replay_through_the_controller(mfneupan, env, cfg, scenes, rec, batch=1, steps=5)
    sq, n = np.asarray(rec.velocity_sq_error), np.asarray(rec.velocity_count)
    assert np.all(n[:, :20] > 0)
    # a lone constant-velocity mover: the tracker settles within a second
    late = np.sqrt(sq[0, 10:].sum() / n[0, 10:].sum())
    assert late < 0.15, late
    m = M.episode_metrics(rec, cfg)
    assert np.all(np.isfinite(m["velocity_rmse"])) and not m["collision"].any()
    oracle = run(True)  # true velocities replace the estimates: no error left
    assert float(np.max(np.asarray(oracle.velocity_sq_error))) < 1e-10
    assert np.asarray(oracle.velocity_count).sum() > 0
    with pytest.raises(ValueError, match="horizon"):
        bad = spec._replace(multiframe=dataclasses.replace(spec.multiframe, horizon=pcfg.receding + 1))
        M.rollout(mfneupan.planner.params, pcfg, env, one, path, multiframe=bad)


def test_make_env_logs_no_device_notice(caplog):
    """MJX's INFO line on its device choice (put_model, make_data) stays out of the entry
    points' output."""
    import logging

    from mujoco import mjx

    with caplog.at_level(logging.INFO):
        env = M.make_env(M.MjxSceneConfig(num_obstacles=2), ROBOT)
        jax.eval_shape(lambda: mjx.make_data(env.model, impl=M._IMPL))  # as the rollout calls it
        logging.getLogger().info("after")
    msgs = [r.getMessage() for r in caplog.records]
    assert "after" in msgs and not any("default device" in m for m in msgs)
