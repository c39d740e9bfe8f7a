"""IR-SIM closed loop: scan -> world points, routes, one short episode, result schema."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from mfneupan_jax import sim as ie
from mfneupan_jax.sim import irsim_env

pytest.importorskip("irsim")

ROOT = Path(__file__).resolve().parents[1]
WORLDS = ROOT / "configs" / "worlds"
SHARED = ROOT.parent / "shared" / "anchors" / "irsim_worlds"


class PurePursuit:
    """Obstacle-blind stand-in controller: pure pursuit along the route polyline, slows at the end."""

    uses_true_velocities = False

    def __init__(self, speed=2.0, lookahead=1.5, w_max=3.0):
        self.speed, self.lookahead, self.w_max = speed, lookahead, w_max
        self.calls = []

    def reset(self, pose, route_waypoints, curve_style, min_radius):
        self.route = np.asarray(route_waypoints)[:, :2]
        self.seg = 0

    def act(self, obs):
        self.calls.append(obs)
        x, y, th = obs.pose
        p = np.array([x, y])
        # advance along the polyline while the next waypoint is within the lookahead
        while self.seg < len(self.route) - 1 and np.linalg.norm(self.route[self.seg + 1] - p) < self.lookahead:
            self.seg += 1
        target = self.route[min(self.seg + 1, len(self.route) - 1)]
        d = target - p
        dist_end = np.linalg.norm(self.route[-1] - p)
        alpha = math.atan2(d[1], d[0]) - th
        alpha = (alpha + math.pi) % (2 * math.pi) - math.pi
        v = min(self.speed, 1.5 * dist_end) * max(math.cos(alpha), 0.0)
        w = float(np.clip(2.5 * alpha, -self.w_max, self.w_max))
        return ie.ControlResult(np.array([v, w]), bool(dist_end < 0.1), {"stopped": False})


# ---------------------------------------------------------------------------- scan conversion


def test_scan_to_world_points_wall_hand_case():
    # Robot at (1, 2) heading +30 deg, sensor mounted 0.5 m ahead, rotated by -30 deg, so the
    # sensor looks along world +x; a wall at x = 5. Beam a hits the wall at range
    # (5 - x_s) / cos(a) where x_s is the sensor's world x.
    th = math.radians(30.0)
    pose = np.array([1.0, 2.0, th])
    offset = (0.5, 0.0, -th)
    xs, ys = 1.0 + 0.5 * math.cos(th), 2.0 + 0.5 * math.sin(th)
    angles = np.linspace(-math.pi / 2, math.pi / 2, 11)
    ranges = np.where(np.abs(angles) < 1.2, (5.0 - xs) / np.cos(angles), 10.0)
    pts, idx = ie.scan_to_world_points(ranges, angles, pose, range_max=10.0, sensor_offset=offset)
    expected_idx = np.flatnonzero(np.abs(angles) < 1.2)
    np.testing.assert_array_equal(idx, expected_idx)
    np.testing.assert_allclose(pts[:, 0], 5.0, atol=1e-12)
    np.testing.assert_allclose(pts[:, 1], ys + (5.0 - xs) * np.tan(angles[expected_idx]), atol=1e-12)


def test_scan_to_world_points_drops_misses_and_invalid():
    angles = np.array([-0.5, 0.0, 0.5])
    ranges = np.array([2.0, 10.0, np.inf])
    pts, idx = ie.scan_to_world_points(ranges, angles, np.zeros(3), range_max=10.0)
    assert pts.shape == (1, 2) and idx.tolist() == [0]
    pts, idx = ie.scan_to_world_points(
        ranges, angles, np.zeros(3), 10.0, valid=np.array([False, True, True])
    )
    assert pts.shape == (0, 2)


WALL_WORLD = """
world: {width: 20, height: 20, step_time: 0.1, sample_time: 0.1, collision_mode: 'stop'}
robot:
  - kinematics: {name: 'diff'}
    shape: {name: 'rectangle', length: 1.6, width: 2.0}
    state: [1, 2, 0.4]
    goal: [3, 2, 0]
    sensors:
      - {type: 'lidar2d', range_min: 0, range_max: 10, angle_range: 3.1415926, number: 100,
         noise: False, offset: [0.5, 0.2, -0.4]}
obstacle:
  - number: 1
    distribution: {name: 'manual'}
    shape: [{name: 'rectangle', length: 1.0, width: 30}]
    state: [[6.5, 2, 0]]
"""


def test_irsim_scan_lands_on_wall(tmp_path):
    # A wall whose near face is x = 6 (rectangle centred at 6.5, 1 m thick); robot rotated, sensor
    # offset and rotated: every converted return must lie on the face.
    world = tmp_path / "wall.yaml"
    world.write_text(WALL_WORLD)
    env = ie.make_env(world, seed=0)
    try:
        pose, pts, vel, _ = irsim_env._observe(env)
        assert len(pts) > 30
        np.testing.assert_allclose(pts[:, 0], 6.0, atol=1e-9)
        np.testing.assert_allclose(vel, 0.0)
        # the sensor looks along world +x (0.4 - 0.4 = 0): returns are symmetric around its y
        ys = 2.0 + 0.5 * math.sin(0.4) + 0.2 * math.cos(0.4)
        assert abs(np.median(pts[:, 1]) - ys) < 0.2
    finally:
        env.end(0)


def test_irsim_true_point_velocities_dynamic_world():
    # dyna_non_obs: omni movers. Every point lies on an obstacle surface and carries that
    # obstacle's world-frame velocity.
    import shapely

    world = SHARED / "dyna_non_obs" / "env.yaml"
    if not world.is_file():
        pytest.skip("shared reference worlds not available")
    env = ie.make_env(world, seed=1)
    try:
        moving = 0
        for _ in range(30):
            _, pts, vel, _ = irsim_env._observe(env)
            if len(pts):
                own = irsim_env._point_owner(env, pts)
                geoms = np.asarray([env.obstacle_list[k].geometry for k in own], dtype=object)
                assert np.max(shapely.distance(shapely.points(pts), geoms)) < 1e-6
                true_v = np.stack([env.obstacle_list[k].velocity_xy.reshape(2) for k in own])
                np.testing.assert_allclose(vel, true_v, atol=1e-12)
                moving += int(np.sum(np.linalg.norm(vel, axis=1) > 0.05))
            env.step(np.array([[1.0], [0.2]]))
        assert moving > 0
    finally:
        env.end(0)


PHANTOM_WORLD = """
world: {width: 20, height: 20, step_time: 0.1, sample_time: 0.1, collision_mode: 'stop'}
robot:
  - kinematics: {name: 'diff'}
    shape: {name: 'rectangle', length: 1.6, width: 2.0}
    state: [0, 0, 0]
    goal: [3, 0, 0]
    sensors:
      - {type: 'lidar2d', range_min: 0, range_max: 10, angle_range: 3.1415926, number: 100, noise: False}
obstacle:
  - number: 1
    distribution: {name: 'manual'}
    shape: [{name: 'polygon', vertices: [[3, 4], [3, 4], [5, 4], [5, 6], [3, 6]]}]
    state: [[0, 0, 0]]
"""


def test_phantom_returns_of_repeated_vertex_are_repaired(tmp_path):
    # A square with a repeated vertex: IR-SIM 2.12.0 reports hits in free space on most beams.
    import shapely

    world = tmp_path / "phantom.yaml"
    world.write_text(PHANTOM_WORLD)
    env = ie.make_env(world, seed=0)
    try:
        square = shapely.box(3, 4, 5, 6)
        _, raw, _, n_raw = irsim_env._observe(env, repair=False)
        _, pts, vel, n_rep = irsim_env._observe(env, repair=True)
        assert n_raw == 0 and n_rep > 0
        assert shapely.distance(shapely.points(raw), square).max() > 1.0  # the simulator's phantoms
        assert len(pts) > 5 and shapely.distance(shapely.points(pts), square).max() < 1e-9
        # exact returns: the square spans bearings atan2(4, 5) .. atan2(6, 3) from the origin
        bearing = np.arctan2(pts[:, 1], pts[:, 0])
        assert bearing.min() >= math.atan2(4, 5) - 0.04 and bearing.max() <= math.atan2(6, 3) + 0.04
        np.testing.assert_allclose(vel, 0.0)
    finally:
        env.end(0)


# ---------------------------------------------------------------------------- routes and worlds


def test_load_route_reference_format(tmp_path):
    f = tmp_path / "route.yaml"
    f.write_text(
        "receding: 10\nipath:\n  waypoints: [[23, 30, -1.57], [41, 28, -1], [30, 38, 2]]\n"
        "  curve_style: 'dubins'\n  min_radius: 3.0\n  loop: False\n"
    )
    r = ie.load_route(f)
    assert r.waypoints.shape == (3, 3) and r.curve_style == "dubins" and r.min_radius == 3.0
    full = ie.build_route(np.array([10.0, 42.0, 1.57]), None, r)
    assert full.waypoints.shape == (4, 3) and full.waypoints[0].tolist() == [10.0, 42.0, 1.57]
    # a first waypoint equal to the start is not repeated
    same = ie.build_route(np.array([23.0, 30.0, 0.0]), None, r)
    assert same.waypoints.shape == (3, 3)
    # without a route: start -> goal
    sg = ie.build_route(np.zeros(3), np.array([5.0, 1.0, 0.3]), None)
    assert sg.waypoints.tolist() == [[0, 0, 0], [5, 1, 0.3]] and sg.curve_style == "line"
    bad = tmp_path / "bad.yaml"
    bad.write_text("ipath: {curve_style: line}\n")
    with pytest.raises(ValueError, match="waypoints"):
        ie.load_route(bad)
    with pytest.raises(ValueError, match="curve_style"):
        ie.Route(np.zeros((2, 3)), "spline")


def test_shared_dyna_obs_route_is_a_100m_loop():
    f = SHARED / "dyna_obs" / "reference_planner.yaml"
    if not f.is_file():
        pytest.skip("shared reference worlds not available")
    full = ie.build_route(np.array([10.0, 42.0, 1.57]), None, ie.load_route(f))
    length = np.sum(np.linalg.norm(np.diff(full.waypoints[:, :2], axis=0), axis=1))
    assert full.waypoints.shape == (6, 3) and 90.0 < length < 120.0


def test_resolve_world_names_and_paths():
    assert ie.resolve_world("small", WORLDS) == (WORLDS / "small.yaml").resolve()
    assert ie.resolve_world(str(WORLDS / "corridor.yaml"), WORLDS).name == "corridor.yaml"
    with pytest.raises(FileNotFoundError, match="random_static"):
        ie.resolve_world("no_such_world", WORLDS)


@pytest.mark.parametrize("name", sorted(p.stem for p in WORLDS.glob("*.yaml")))
def test_shipped_worlds_build(name):
    env = ie.make_env(WORLDS / f"{name}.yaml", seed=0)
    try:
        assert env.robot.lidar.number == 100 and env.robot.lidar.range_max == 10
        assert np.isclose(env.robot.lidar.angle_range, math.pi, atol=1e-6)
        assert irsim_env._clearance(env) > 1.0  # nothing spawns on the robot
        env.step(np.zeros((2, 1)))
    finally:
        env.end(0)


# ---------------------------------------------------------------------------- episodes


def _check_schema(report):
    assert set(report) >= {"episodes", "summary"}
    for ep in report["episodes"]:
        for key, typ in [
            ("seed", int), ("success", bool), ("collision", bool), ("steps", int),
            ("path_length_m", float), ("min_clearance_m", float),
            ("step_ms_median", float), ("step_ms_p95", float),
        ]:
            assert isinstance(ep[key], typ), (key, ep[key])
        assert "_step_ms" not in ep
    s = report["summary"]
    for key in ["episodes", "success", "success_rate", "collision", "timeout",
                "path_length_m_median_of_successes", "step_ms_median", "step_ms_p95"]:
        assert key in s
    json.dumps(report)  # JSON-serializable


def test_short_episode_standin_controller_succeeds():
    ctrl = PurePursuit(speed=3.0)
    report = ie.run_episodes(
        WORLDS / "small.yaml", lambda: ctrl, seeds=[0, 1], settings=ie.EpisodeSettings(max_steps=60)
    )
    _check_schema(report)
    for ep in report["episodes"]:
        assert ep["success"] and not ep["collision"], ep
        assert 7.9 < ep["path_length_m"] < 8.5
        assert ep["final_distance_m"] < 0.1
        # obstacles beside the route: clearance is the exact polygon-to-shape distance
        assert 1.0 < ep["min_clearance_m"] < 3.3
    assert report["summary"]["success"] == 2 and report["summary"]["success_rate"] == 1.0
    # the controller saw world-frame points (the obstacles beside the route) and no velocities
    seen = np.concatenate([o.points for o in ctrl.calls])
    assert len(seen) > 0 and np.all(np.abs(seen[:, 1]) > 2.0)
    assert all(o.velocities is None for o in ctrl.calls)
    assert [o.step_index for o in ctrl.calls[:3]] == [0, 1, 2]
    txt = ie.format_table(report)
    assert "success 2/2" in txt


def test_collision_fails_and_ends_episode(tmp_path):
    # drive straight into the wall: stop mode freezes the robot, the episode ends as a collision
    world = tmp_path / "wall.yaml"
    world.write_text(WALL_WORLD)
    route = ie.Route(np.array([[12.0, 2.0, 0.0]]), "line")
    ep = ie.run_episode(world, PurePursuit(speed=3.0, lookahead=0.5), 0, route,
                        ie.EpisodeSettings(max_steps=200))
    assert ep["collision"] and not ep["success"] and not ep["timeout"]
    assert ep["steps"] < 60 and ep["min_clearance_m"] == 0.0
    assert "trajectory" not in ep


def test_recorded_trajectory_route_and_obstacles_and_their_figure(tmp_path):
    from mfneupan_jax.plots import episodes_figure

    world = tmp_path / "wall.yaml"
    world.write_text(WALL_WORLD)
    route = ie.Route(np.array([[12.0, 2.0, 0.0]]), "line")
    ep = ie.run_episode(world, PurePursuit(speed=3.0, lookahead=0.5), 0, route,
                        ie.EpisodeSettings(max_steps=200, record_trajectory=True))
    tr = np.asarray(ep["trajectory"])
    assert tr.shape == (ep["steps"] + 1, 3)
    np.testing.assert_allclose(tr[0], [1.0, 2.0, 0.4], atol=1e-9)
    assert np.asarray(ep["route"])[-1].tolist() == [12.0, 2.0]
    # the wall: one closed outline, its x extent that of the 1 m thick rectangle at x = 6.5
    (wall,) = ep["obstacles"]
    xy = np.asarray(wall["outline"])
    np.testing.assert_allclose([xy[:, 0].min(), xy[:, 0].max()], [6.0, 7.0], atol=1e-6)
    np.testing.assert_allclose(xy[0], xy[-1])
    report = {"episodes": [ep], "summary": ie.summarize([dict(ep, _step_ms=[1.0])])}
    fig = episodes_figure(report, title="wall")
    ax = fig.axes[0]
    # obstacle outline, route, path, start marker, collision marker
    assert len(ax.lines) + len(ax.patches) >= 5
    assert any(ln.get_marker() == "x" for ln in ax.lines)
    fig.savefig(tmp_path / "w.png")
    assert (tmp_path / "w.png").stat().st_size > 1000


def test_trace_logs_each_step_the_command_flags_and_the_obstacles_near(tmp_path):
    """trace_radius > 0: one row per step with the pose the controller saw, its command, the
    policy flags it reports and the obstacles whose centre is within the radius (true state)."""
    world = tmp_path / "wall.yaml"
    world.write_text(WALL_WORLD)
    route = ie.Route(np.array([[12.0, 2.0, 0.0]]), "line")
    ctrl = PurePursuit(speed=3.0, lookahead=0.5)
    ep = ie.run_episode(world, ctrl, 0, route,
                        ie.EpisodeSettings(max_steps=200, record_trajectory=True, trace_radius=100.0))
    tr = ep["trace"]
    assert len(tr) == ep["steps"] == len(ctrl.calls)
    np.testing.assert_allclose([r["pose"] for r in tr], np.asarray(ep["trajectory"])[:-1], atol=1e-4)
    assert [r["t"] for r in tr[:3]] == [0, 1, 2] and all(r["stopped"] is False for r in tr)
    assert "stall" not in tr[0]  # a flag the controller does not report is left out
    (wall,) = tr[0]["obstacles"]  # the wall's centre (6.5, 2) from the start pose (1, 2, 0.4 rad)
    assert wall["static"] and wall["velocity"] == [0.0, 0.0]
    assert wall["distance_m"] == pytest.approx(5.5, abs=1e-3)
    assert wall["bearing_deg"] == pytest.approx(-math.degrees(0.4), abs=0.1)
    near = ie.run_episode(world, PurePursuit(speed=3.0, lookahead=0.5), 0, route,
                          ie.EpisodeSettings(max_steps=5, trace_radius=1.0))
    assert all(r["obstacles"] == [] for r in near["trace"])  # 5.5 m away: outside the radius
    assert "trace" not in ie.run_episode(world, PurePursuit(), 0, route, ie.EpisodeSettings(max_steps=2))
    with pytest.raises(ValueError, match="trace_radius"):
        ie.run_episode(world, PurePursuit(), 0, route, ie.EpisodeSettings(max_steps=2, trace_radius=-1.0))


def test_trace_velocities_are_world_frame_for_diff_drive_movers():
    """A traced mover's velocity is its world-frame [vx, vy] (IR-SIM's velocity_xy), not a
    diff-drive mover's [v, w]: the one that moved its centre there over the last step (to the
    turn within that step)."""
    world = SHARED / "dyna_obs" / "env.yaml"
    if not world.is_file():
        pytest.skip("shared reference worlds not available")
    ep = ie.run_episode(world, PurePursuit(speed=0.0), 0, None,
                        ie.EpisodeSettings(max_steps=6, trace_radius=1000.0))
    moved = 0
    for r0, r1 in zip(ep["trace"][:-1], ep["trace"][1:]):
        for o0, o1 in zip(*(sorted((o for o in r["obstacles"] if not o["static"]), key=lambda o: o["center"])
                            for r in (r0, r1))):
            step = (np.asarray(o1["center"]) - np.asarray(o0["center"])) / 0.1
            np.testing.assert_allclose(step, o1["velocity"], atol=0.1)
            moved += np.hypot(*o1["velocity"]) > 0.3
    assert moved > 0


def test_true_velocity_hook_and_metrics():
    class Oracle(PurePursuit):
        uses_true_velocities = True

        def act(self, obs):
            res = super().act(obs)
            n = len(obs.points)
            return ie.ControlResult(
                res.action, res.arrived,
                {"point_velocities": obs.velocities + 0.1, "point_track_ids": np.zeros(n, int)},
            )

    world = SHARED / "dyna_non_obs" / "env.yaml"
    if not world.is_file():
        pytest.skip("shared reference worlds not available")
    ctrl = Oracle(speed=1.0)
    ep = ie.run_episode(world, ctrl, 1, None, ie.EpisodeSettings(max_steps=30))
    assert any(len(o.points) for o in ctrl.calls)
    assert all(o.velocities is not None and o.velocities.shape == o.points.shape for o in ctrl.calls)
    assert ep["velocity_rmse_mps"] == pytest.approx(0.1 * math.sqrt(2), rel=1e-6)
    assert ep["id_switches"] == 0


def test_shadow_estimates_are_scored_like_the_controllers_own():
    class Shadowed(PurePursuit):
        uses_true_velocities = True

        def act(self, obs):
            res = super().act(obs)
            n = len(obs.points)
            return ie.ControlResult(res.action, res.arrived, {"point_velocities": obs.velocities,
                                                              "point_track_ids": np.zeros(n, int)})

        def shadow_estimates(self, obs):
            n = len(obs.points)
            return {"off": (obs.velocities + [0.3, 0.4], np.zeros(n, int)),
                    "no_ids": (obs.velocities, None)}

    world = SHARED / "dyna_non_obs" / "env.yaml"
    if not world.is_file():
        pytest.skip("shared reference worlds not available")
    report = ie.run_episodes(world, lambda: Shadowed(speed=1.0), [1, 2], None, ie.EpisodeSettings(max_steps=20))
    for ep in report["episodes"]:
        assert ep["velocity_rmse_mps"] == pytest.approx(0.0, abs=1e-9)
        assert ep["shadow_perception"]["off"]["velocity_rmse_mps"] == pytest.approx(0.5, rel=1e-6)
        assert ep["shadow_perception"]["off"]["id_switches"] == 0
        assert ep["shadow_perception"]["no_ids"] == {"velocity_rmse_mps": pytest.approx(0.0, abs=1e-9),
                                                     "velocity_rmse_moving_mps": pytest.approx(0.0, abs=1e-9),
                                                     "id_switches": None}
    s = report["summary"]["shadow_perception"]
    assert s["off"]["velocity_rmse_mps_mean"] == pytest.approx(0.5, rel=1e-6)
    assert s["off"]["id_switches_total"] == 0 and s["no_ids"]["id_switches_total"] is None
    text = ie.format_table(report)
    assert "tracking" in text and "off" in text and "0.500" in text
    json.dumps(report)  # JSON-ready


def test_controller_registry():
    assert {"neupan", "neupan_gtvel", "mfneupan"} <= set(ie.CONTROLLERS)
    ie.register_controller("_test_pp", lambda cfg, robot: PurePursuit(**cfg))
    c = ie.make_controller("_test_pp", {"speed": 1.0}, None)
    assert isinstance(c, ie.Controller) and c.speed == 1.0
    ie.register_controller("_test_lazy", "no_such_module_xyz:factory")
    with pytest.raises(ImportError, match="no_such_module_xyz"):
        ie.make_controller("_test_lazy", {}, None)
    with pytest.raises(KeyError, match="registered"):
        ie.make_controller("_nope", {}, None)


# ---------------------------------------------------------------------------- the real planner


def _load_yaml(p):
    import yaml

    return yaml.safe_load(Path(p).read_text())


def test_short_episode_real_planner_and_gtvel_config():
    """A few dozen steps of the shipped planner (planner/neupan, robot/diff) on the small world."""
    pytest.importorskip("mfneupan_jax.planner")
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base=None):
        base = compose(config_name="run_irsim", overrides=["world=small", "planner=neupan"])
        gt = compose(config_name="run_irsim", overrides=["planner=neupan_gtvel"])
    from omegaconf import OmegaConf

    planner_cfg = OmegaConf.to_container(base.planner, resolve=True)
    robot_cfg = OmegaConf.to_container(base.robot, resolve=True)
    assert OmegaConf.to_container(gt.planner, resolve=True) == planner_cfg
    assert planner_cfg == _load_yaml(ROOT / "configs" / "planner" / "neupan.yaml")

    report = ie.run_episodes(
        ie.resolve_world(base.world, WORLDS),
        lambda: ie.make_controller("neupan", planner_cfg, robot_cfg),
        seeds=[0],
        settings=ie.EpisodeSettings(max_steps=60, trace_radius=3.0),
    )
    _check_schema(report)
    ep = report["episodes"][0]
    assert ep["success"] and not ep["collision"], ep
    assert 7.9 < ep["path_length_m"] < 9.0 and ep["min_clearance_m"] > 1.0
    # the planner's policy flags reach the trace
    row = ep["trace"][0]
    assert {"stall", "stall_break", "escape", "danger", "stopped", "min_distance"} <= set(row)
    assert isinstance(row["stall"], int) and row["escape"] is False


_TIMING_KEYS = ("step_ms_median", "step_ms_p95", "step_ms_first", "step_ms_median_after_first",
                "step_ms_p95_after_first")


def test_workers_give_the_sequential_episodes():
    """run_episodes(workers=2) runs the seeds in two processes: the same episodes, seed for seed,
    in the order of the seeds (timings aside); workers > 1 needs a picklable ControllerSpec."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base=None):
        base = compose(config_name="run_irsim", overrides=["world=random_dynamic", "planner=dwa"])
    spec = ie.ControllerSpec("dwa", OmegaConf.to_container(base.planner, resolve=True),
                             OmegaConf.to_container(base.robot, resolve=True))
    world = ie.resolve_world("random_dynamic", WORLDS)
    settings = ie.EpisodeSettings(max_steps=25)
    seen = []
    par = ie.run_episodes(world, spec, [2, 0, 1], settings=settings, workers=2,
                          on_episode=lambda e: seen.append(e["seed"]))
    seq = ie.run_episodes(world, spec, [2, 0, 1], settings=settings)
    strip = lambda eps: [{k: v for k, v in e.items() if k not in _TIMING_KEYS} for e in eps]  # noqa: E731
    assert [e["seed"] for e in par["episodes"]] == [2, 0, 1] and sorted(seen) == [0, 1, 2]
    assert strip(par["episodes"]) == strip(seq["episodes"])
    with pytest.raises(ValueError, match="ControllerSpec"):
        ie.run_episodes(world, spec.build, [0, 1], settings=settings, workers=2)


def test_with_lidar_patches_only_the_robot_lidar(tmp_path):
    """``with_lidar`` (run_irsim's ``lidar.*`` sensing ablation): a copy of the world with the
    robot's lidar2d changed; the built scene scans 360 degrees with the new beam count."""
    src = WORLDS / "small.yaml"
    dst = ie.with_lidar(src, tmp_path, angle_range=2 * math.pi, number=200, range_max=None)
    assert dst == tmp_path / "small" / "env.yaml"
    a, b = _load_yaml(src), _load_yaml(dst)
    lid_a, lid_b = a["robot"][0]["sensors"][0], b["robot"][0]["sensors"][0]
    assert lid_b["angle_range"] == pytest.approx(2 * math.pi) and lid_b["number"] == 200
    assert {k: v for k, v in lid_b.items() if k not in ("angle_range", "number")} == {
        k: v for k, v in lid_a.items() if k not in ("angle_range", "number")}
    assert {k: v for k, v in b.items() if k != "robot"} == {k: v for k, v in a.items() if k != "robot"}
    env = ie.make_env(dst, 0)
    try:
        scan = env.get_lidar_scan()
        assert len(scan["ranges"]) == 200
        assert scan["angle_max"] - scan["angle_min"] == pytest.approx(2 * math.pi, abs=1e-6)
    finally:
        env.end(0)
    with pytest.raises(ValueError, match="unknown lidar keys"):
        ie.with_lidar(src, tmp_path, fov=1.0)
    with pytest.raises(ValueError, match="positive"):
        ie.with_lidar(src, tmp_path, number=0)
    with pytest.raises(ValueError, match="integer"):
        ie.with_lidar(src, tmp_path, number=10.5)
