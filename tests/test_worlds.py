"""IR-SIM world YAMLs as JAX scenes (mfneupan_jax.sim.worlds) against independent references:
shapely for the ray caster and the clearances, IR-SIM's own RVO for the movers' choice."""

from __future__ import annotations

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from shapely.geometry import LineString, Point, Polygon

from mfneupan_jax.sim import worlds

ROOT = Path(__file__).resolve().parents[1]
ANCHORS = ROOT.parent / "shared" / "anchors" / "irsim_worlds"
WORLDS = sorted(ANCHORS.glob("*/env.yaml")) + sorted((ROOT / "configs" / "worlds").glob("*.yaml"))


# Jitted once per world (the spec is static): run eagerly, each call compiles its inner loops anew.
sample_scene = jax.jit(worlds.sample_scene, static_argnums=1)
lidar_scan = jax.jit(worlds.lidar_scan, static_argnums=0)
robot_clearance = jax.jit(worlds.robot_clearance, static_argnums=0)
step_obstacles = jax.jit(worlds.step_obstacles, static_argnums=0)


def _poly(vertices, r):
    v = np.asarray(vertices, np.float64)
    return Point(v[0]).buffer(float(r), 256) if r > 0 else Polygon(v)


@pytest.mark.parametrize("path", WORLDS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_every_shipped_world_loads(path):
    spec = worlds.load_world(path)
    assert spec.num_obstacles >= 1 and spec.lidar.number >= 1 and spec.dt > 0
    assert hash(spec)  # a static argument of the jitted rollout


def test_dyna_non_obs_as_the_yaml_says():
    spec = worlds.load_world(ANCHORS / "dyna_non_obs" / "env.yaml")
    assert spec.num_obstacles == 11 and spec.collision_mode == "unobstructed_obstacles"
    names = [dict(o.shape)["name"] for o in spec.objects]
    # IR-SIM's rule: the shape list is padded with its last entry (the random polygon)
    assert names[:3] == ["polygon", "circle", "circle"] and names[3:] == ["polygon"] * 8
    assert all(o.behavior == "rvo" and o.kinematics == "omni" and o.wander for o in spec.objects)
    assert spec.objects[0].vmax == (1.0, 1.0) and spec.objects[0].factor == 0.5
    assert spec.lidar.number == 100 and spec.lidar.range_max == 10.0
    scene = sample_scene(jax.random.PRNGKey(3), spec)
    np.testing.assert_allclose(np.asarray(scene.radius[:3]), [0.0, 1.5, 1.0])
    lo, hi = np.array([5, 15]), np.array([45, 35])
    pos = np.asarray(scene.pose[:, :2])
    assert np.all(pos >= lo) and np.all(pos <= hi)
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.eye(11) * 99
    assert d.min() >= 1.0  # the distribution's min_distance
    # a random polygon: 4-10 distinct vertices with its average radius in 0.5-1.5 m
    v = np.unique(np.round(np.asarray(scene.local[5]), 6), axis=0)
    assert 4 <= len(v) <= 10 and 0.25 < np.mean(np.linalg.norm(v, axis=1)) < 2.5
    other = sample_scene(jax.random.PRNGKey(4), spec)
    assert not np.allclose(np.asarray(other.pose), np.asarray(scene.pose))


@pytest.mark.parametrize("doc, message", [
    ({"world": {"collision_mode": "bounce"}}, "collision_mode"),
    ({"robot": [{"kinematics": {"name": "acker"}}]}, "diff-drive"),
    ({"obstacle": [{"shape": {"name": "ellipse"}}]}, "unknown obstacle shape"),
    ({"obstacle": [{"kinematics": {"name": "omni"}, "behavior": {"name": "sfm"}}]}, "behaviour"),
    ({"obstacle": [{"distribution": {"name": "circle"}}]}, "distribution"),
])
def test_what_it_cannot_represent_is_an_error(doc, message):
    base = {"world": {}, "robot": [{"shape": {"name": "rectangle"}, "sensors": [{"type": "lidar2d"}]}],
            "obstacle": [{"shape": {"name": "circle", "radius": 1.0}}]}
    for k, v in doc.items():
        base[k] = v if k != "robot" else [{**base["robot"][0], **v[0]}]
    with pytest.raises(ValueError, match=message):
        worlds.spec_from_dict(base, "test.yaml")


def _random_shapes(rng, n, V):
    local, radius = [], []
    for i in range(n):
        if i % 3 == 0:
            local.append(np.zeros((V, 2)))
            radius.append(rng.uniform(0.3, 1.5))
        else:
            k = rng.integers(3, V + 1)
            ang = np.sort(rng.uniform(0, 2 * np.pi, k))
            rad = rng.uniform(0.4, 1.6, k)
            p = np.stack([rad * np.cos(ang), rad * np.sin(ang)], 1)
            local.append(np.concatenate([p, np.repeat(p[-1:], V - k, 0)]))  # padded as the module pads
            radius.append(0.0)
    pose = np.concatenate([rng.uniform(-8, 8, (n, 2)), rng.uniform(-np.pi, np.pi, (n, 1))], 1)
    shapes = np.asarray(worlds.world_shapes(jnp.asarray(np.array(local), jnp.float32),
                                            jnp.asarray(pose, jnp.float32)), np.float64)
    return shapes, np.array(radius)


_ray_cast = jax.jit(worlds.ray_cast, static_argnums=4)


def test_ray_cast_matches_shapely():
    rng = np.random.default_rng(0)
    shapes, radius = _random_shapes(rng, 9, 8)
    geoms = [_poly(s, r) for s, r in zip(shapes, radius)]
    origin = np.array([0.3, -0.2])
    while any(g.contains(Point(origin)) for g in geoms):
        origin = origin + 1.0
    angles = np.linspace(-np.pi, np.pi, 180, endpoint=False)
    rng_j, owner = _ray_cast(jnp.asarray(origin, jnp.float32), jnp.asarray(angles, jnp.float32),
                             jnp.asarray(shapes, jnp.float32), jnp.asarray(radius, jnp.float32), 12.0)
    rng_j, owner = np.asarray(rng_j), np.asarray(owner)
    hits = 0
    for a, r, o in zip(angles, rng_j, owner):
        ray = LineString([origin, origin + 12.0 * np.array([math.cos(a), math.sin(a)])])
        best, who = 12.0, -1
        for k, g in enumerate(geoms):
            x = ray.intersection(g.boundary if g.geom_type == "Polygon" else g.exterior)
            if not x.is_empty:
                d = Point(origin).distance(x)
                if d < best:
                    best, who = d, k
        assert r == pytest.approx(best, abs=2e-3)
        assert o == who
        hits += who >= 0
    assert hits > 30  # the scene is not empty


def test_shape_clearance_matches_shapely():
    rng = np.random.default_rng(1)
    shapes, radius = _random_shapes(rng, 12, 7)
    fn = jax.jit(jax.vmap(jax.vmap(worlds.shape_clearance, (None, None, 0, 0)), (0, 0, None, None)))
    got = np.asarray(fn(*(jnp.asarray(a, jnp.float32) for a in (shapes, radius, shapes, radius))))
    geoms = [_poly(s, r) for s, r in zip(shapes, radius)]
    apart = 0
    for i in range(12):
        for j in range(12):
            if i == j:
                continue
            d = geoms[i].distance(geoms[j])
            if d > 0:
                apart += 1
                assert got[i, j] == pytest.approx(d, abs=2e-3)
            else:
                assert got[i, j] <= 1e-3  # in contact (negative: by how much for two circles)
    assert apart >= 60


def test_rvo_choice_matches_irsim():
    """The mover's velocity is IR-SIM's reciprocal_vel_obs choice for the same states."""
    from irsim.lib.algorithm.rvo import reciprocal_vel_obs

    rng = np.random.default_rng(2)
    m = 6
    fn = jax.jit(worlds._rvo_velocity, static_argnums=11)
    checked_inside = 0
    for trial in range(12):
        p = rng.uniform(-1, 1, 2)
        v = rng.uniform(-0.8, 0.8, 2)
        r = rng.uniform(0.3, 1.0)
        v_des = rng.uniform(-1.5, 1.5, 2)
        k = rng.integers(1, m + 1)
        nb_p = p + rng.uniform(-2.5, 2.5, (m, 2))
        nb_v = rng.uniform(-1, 1, (m, 2))
        nb_r = rng.uniform(0.3, 1.2, m)
        ok = np.arange(m) < k
        vmax, acce, factor = np.array([1.0, 0.7]), 1.0, 0.5 + trial % 2
        ref = reciprocal_vel_obs([*p, *v, r, *v_des], [[*nb_p[i], *nb_v[i], nb_r[i]] for i in range(k)],
                                 vxmax=vmax[0], vymax=vmax[1], acce=acce, factor=factor).cal_vel("rvo")
        got = fn(*(jnp.asarray(a, jnp.float32) for a in (p, v, r, v_des, nb_p, nb_v, nb_r)),
                 jnp.asarray(ok), jnp.asarray(vmax, jnp.float32), acce, factor, 41)
        np.testing.assert_allclose(np.asarray(got), ref, atol=1e-4)
        checked_inside += np.linalg.norm(np.asarray(ref) - v_des) > 0.1
    assert checked_inside >= 3  # cones in the way, not only free desired velocities


def _head_on_pairs(behaviors, mode: str = "unobstructed"):
    """Pairs of movers head on, one pair per behaviour, 40 m apart (out of each other's range):
    the gap within each pair over 150 steps, and the last state."""
    group = lambda b, y: {  # noqa: E731
        "number": 2, "distribution": {"name": "manual"}, "kinematics": {"name": "omni"},
        "state": [[-5, y, 0], [5, y + 0.05, 0]], "goal": [[5, y, 0], [-5, y, 0]],
        "shape": {"name": "circle", "radius": 0.5}, "behavior": {"name": b, "vxmax": 1.0, "vymax": 1.0},
        "vel_min": [-1, -1], "vel_max": [1, 1], "goal_threshold": 0.3}
    doc = {
        "world": {"step_time": 0.1, "collision_mode": mode},
        "robot": [{"shape": {"name": "rectangle", "length": 1.6, "width": 2.0}, "state": [0, -30, 0],
                   "sensors": [{"type": "lidar2d"}]}],
        "obstacle": [group(b, 40.0 * i) for i, b in enumerate(behaviors)],
    }
    spec = worlds.spec_from_dict(doc, "head_on_pairs")
    scene = sample_scene(jax.random.PRNGKey(0), spec)
    st = worlds.init_obstacles(scene)
    gaps = []
    for _ in range(150):
        st = step_obstacles(spec, scene, st, jnp.array([0.0, -30.0, 0.0]), jnp.zeros(2))
        xy = np.asarray(st.pose[:, :2])
        gaps.append(np.linalg.norm(xy[0::2] - xy[1::2], axis=1))
    return np.array(gaps).T, st


def test_rvo_movers_avoid_each_other_and_dash_movers_do_not():
    (gaps, gaps_dash), st = _head_on_pairs(("rvo", "dash"))
    assert gaps.min() > 1.0  # two radii: they never touch
    assert np.linalg.norm(np.asarray(st.pose[0, :2]) - [5, 0]) < 1.5  # and still get there
    assert gaps_dash.min() < 0.2  # head on, straight through each other
    (gaps_stop,), st = _head_on_pairs(("dash",), "stop")  # collision_mode stop: they freeze on contact
    assert bool(st.stopped.all()) and 0.8 < gaps_stop[-1] <= 1.0 and np.ptp(gaps_stop[-20:]) == 0


def test_lidar_and_clearance_match_irsim_on_its_worlds():
    """The same scan as IR-SIM's lidar (its circles are shapely 64-gons: circle_segments=64) and
    the same clearance as its shapely geometry, at poses along the routes of two static worlds."""
    from mfneupan_jax.sim import irsim_env

    for name, poses in (("convex_obs", [(4.0, 25.0, 0.0), (12.0, 22.0, 0.3), (28.0, 26.5, -0.4)]),
                        ("corridor", [(0.0, 20.0, 0.0), (15.0, 19.0, 0.2), (40.0, 21.0, -0.1)])):
        path = ANCHORS / name / "env.yaml"
        env = irsim_env.make_env(path, 0)
        try:
            spec = worlds.load_world(path, circle_segments=64)
            scene = sample_scene(jax.random.PRNGKey(0), spec)
            st = worlds.init_obstacles(scene)
            shapes, radius = worlds.obstacle_arrays(scene, st)
            for pose in poses:
                env.robot.set_state(list(pose))
                env.robot.sensors[0].step(env.robot.state[0:3])
                _, pts, _, _ = irsim_env._observe(env)
                got, hit, _, _ = lidar_scan(spec, jnp.asarray(pose, jnp.float32), shapes, radius, st.vel)
                got = np.asarray(got)[np.asarray(hit)]
                assert got.shape == pts.shape and len(pts) > 5
                np.testing.assert_allclose(got, pts, atol=2e-5)
                clr = float(jnp.min(robot_clearance(spec, jnp.asarray(pose, jnp.float32), shapes, radius)))
                assert max(clr, 0.0) == pytest.approx(irsim_env._clearance(env), abs=1e-4)
        finally:
            env.end(0)


def test_wanderers_draw_new_goals_in_their_range():
    spec = worlds.load_world(ANCHORS / "dyna_non_obs" / "env.yaml")
    scene = sample_scene(jax.random.PRNGKey(0), spec)
    st = worlds.init_obstacles(scene)
    st = st._replace(pose=st.pose.at[:, :2].set(st.goal))  # every mover at its goal
    new = step_obstacles(spec, scene, st, jnp.array([-1.0, 25.0, 0.0]), jnp.zeros(2))
    g = np.asarray(new.goal)
    assert not np.allclose(g, np.asarray(st.goal))
    assert np.all(g >= [5, 15]) and np.all(g <= [45, 35])
