"""Perception: DBSCAN vs scikit-learn, one hand-checked Kalman step, tracking, bad input, batching."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from sklearn.cluster import DBSCAN
from sklearn.metrics import adjusted_rand_score

from mfneupan_jax import perception as P

_dbscan = jax.jit(P.dbscan, static_argnums=(2, 3))
_perceive = jax.jit(P.perceive, static_argnums=0)
_update_tracks = jax.jit(P.update_tracks, static_argnums=0)


def _scene(rng, n, k, spread, noise_frac, size=12.0):
    centres = rng.uniform(-size, size, (k, 2))
    n_noise = int(noise_frac * n)
    blobs = centres[rng.integers(0, k, n - n_noise)] + rng.normal(0, spread, (n - n_noise, 2))
    noise = rng.uniform(-size, size, (n_noise, 2))
    pts = np.concatenate([blobs, noise]).astype(np.float32)
    return pts[rng.permutation(n)]


@pytest.mark.parametrize("spread,noise_frac,min_pts", [
    (0.2, 0.1, 3), (0.5, 0.3, 4), (1.0, 0.5, 2), (0.8, 0.2, 6), (1.5, 0.0, 3),
])
def test_dbscan_matches_sklearn(spread, noise_frac, min_pts):
    rng = np.random.default_rng(int(spread * 100) + min_pts)
    M = 160
    for trial in range(6):
        n = int(rng.integers(10, M + 1))
        pts = _scene(rng, n, int(rng.integers(1, 8)), spread, noise_frac)
        ref = DBSCAN(eps=1.0, min_samples=min_pts).fit(pts.astype(np.float64))
        pad = np.zeros((M, 2), np.float32)
        pad[:n] = pts
        pad[n:] = 1e3 * rng.normal(size=(M - n, 2))  # padding values must not matter
        mask = np.arange(M) < n
        labels, core = _dbscan(jnp.asarray(pad), jnp.asarray(mask), 1.0, min_pts)
        labels, core = np.asarray(labels), np.asarray(core)
        assert np.all(labels[n:] == -1) and not core[n:].any()
        ref_core = np.zeros(n, bool)
        ref_core[ref.core_sample_indices_] = True
        np.testing.assert_array_equal(core[:n], ref_core)
        np.testing.assert_array_equal(labels[:n] == -1, ref.labels_ == -1)  # same noise set
        assert adjusted_rand_score(ref.labels_, labels[:n]) == 1.0
        # the tie rule for border points reproduces scikit-learn's labels exactly
        np.testing.assert_array_equal(labels[:n], ref.labels_)


def test_kalman_one_step_by_hand():
    dt, q, r = 0.1, 2.0, 0.05
    F, Q, R = (np.asarray(a, np.float64) for a in P.kalman_matrices(dt, q, r))
    np.testing.assert_allclose(F, [[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1]])
    # hand values: q^2 dt^4/4 = 1e-4, q^2 dt^3/2 = 2e-3, q^2 dt^2 = 4e-2
    np.testing.assert_allclose(Q[0, 0], 1e-4, rtol=1e-5)
    np.testing.assert_allclose(Q[0, 2], 2e-3, rtol=1e-5)
    np.testing.assert_allclose(Q[2, 2], 4e-2, rtol=1e-5)
    x = np.array([1.0, 2.0, 0.5, -0.5])
    Pm = np.diag([0.01, 0.01, 1.0, 1.0])
    xp, Pp = P.kalman_predict(jnp.asarray(x, jnp.float32), jnp.asarray(Pm, jnp.float32),
                              jnp.asarray(F, jnp.float32), jnp.asarray(Q, jnp.float32))
    # x axis by hand: px = 1 + 0.1*0.5 = 1.05; P_pp = 0.01 + dt^2*1 + 1e-4 = 0.0201,
    # P_pv = dt*1 + 2e-3 = 0.102, P_vv = 1 + 0.04 = 1.04
    np.testing.assert_allclose(np.asarray(xp), [1.05, 1.95, 0.5, -0.5], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(Pp)[0, 0], 0.0201, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(Pp)[0, 2], 0.102, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(Pp)[2, 2], 1.04, rtol=1e-5)
    z = np.array([1.10, 1.90])
    xu, Pu = P.kalman_update(xp, Pp, jnp.asarray(z, jnp.float32), jnp.asarray(R, jnp.float32))
    # gain per axis: S = 0.0201 + 0.0025 = 0.0226; G_p = 0.0201/0.0226, G_v = 0.102/0.0226
    gp, gv = 0.0201 / 0.0226, 0.102 / 0.0226
    np.testing.assert_allclose(np.asarray(xu), [1.05 + gp * 0.05, 1.95 - gp * 0.05,
                                                0.5 + gv * 0.05, -0.5 - gv * 0.05], rtol=1e-5)
    np.testing.assert_allclose(np.asarray(Pu)[0, 0], 0.0201 * (1 - gp), rtol=1e-4)
    np.testing.assert_allclose(np.asarray(Pu)[2, 2], 1.04 - gv * 0.102, rtol=1e-4)


def _centres(zs, C):
    c = np.zeros((C, 2), np.float32)
    v = np.zeros(C, bool)
    c[: len(zs)] = zs
    v[: len(zs)] = True
    return jnp.asarray(c), jnp.asarray(v)


def test_kalman_constant_velocity_smoothed_error():
    cfg = P.PerceptionConfig(max_tracks=4, max_clusters=4, process_noise=0.3, measurement_noise=0.05)
    v = np.array([1.0, 0.5])
    errs = []
    for seed in range(10):
        rng = np.random.default_rng(seed)
        tracks, nid = P.init_tracks(4), jnp.int32(0)
        for k in range(40):
            z = np.array([0.0, 1.0]) + k * cfg.dt * v + rng.normal(0, 0.05, 2)
            c, val = _centres([z], 4)
            tracks, nid, ct, _, _ = _update_tracks(cfg, tracks, nid, c, val, jnp.zeros(4, bool))
            if k >= 20:
                errs.append(np.linalg.norm(np.asarray(tracks.v_hat[0]) - v))
        assert int(nid) == 1 and int(ct[0]) == 0  # one track, never re-born
    assert np.sqrt(np.mean(np.square(errs))) < 0.05


def test_association_crossing_keeps_identities():
    cfg = P.PerceptionConfig(max_tracks=4, max_clusters=4, process_noise=0.5, gate=1.0)
    tracks, nid = P.init_tracks(4), jnp.int32(0)
    ids_a, ids_b = [], []
    for k in range(40):
        t = k * cfg.dt
        a = np.array([-2.0 + 1.0 * t, 0.0])  # along +x
        b = np.array([0.0, -2.0 + 1.0 * t]) + np.array([0.0, 0.3])  # along +y, passes 0.2 m away
        order = [b, a] if k % 2 else [a, b]  # cluster order changes between frames
        c, val = _centres(order, 4)
        tracks, nid, ct, _, _ = _update_tracks(cfg, tracks, nid, c, val, jnp.zeros(4, bool))
        ct = np.asarray(ct)
        tid = np.asarray(tracks.track_id)
        ia, ib = (1, 0) if k % 2 else (0, 1)
        ids_a.append(tid[ct[ia]])
        ids_b.append(tid[ct[ib]])
    assert len(set(ids_a)) == 1 and len(set(ids_b)) == 1 and ids_a[0] != ids_b[0]
    assert int(nid) == 2


def _blob(centre, rng, n=12, r=0.3):
    a = rng.uniform(0, 2 * np.pi, n)
    return np.asarray(centre)[None] + r * np.stack([np.cos(a), np.sin(a)], 1)


def _pad(pts, N=128):
    out = np.zeros((N, pts.shape[1]), np.float32)
    out[: len(pts)] = pts
    return jnp.asarray(out), jnp.asarray(np.arange(N) < len(pts))


def test_perceive_tracks_two_passing_obstacles_and_static_wall():
    cfg = P.PerceptionConfig(process_noise=0.5)
    rng = np.random.default_rng(0)
    state = P.init_state(cfg)
    pose = jnp.zeros(3)
    wall = np.stack([np.linspace(-3, 8, 60), np.full(60, 5.0)], 1)
    for k in range(40):
        t = k * cfg.dt
        a = _blob([1.0 + 1.0 * t, 1.0], rng)
        b = _blob([6.0 - 1.0 * t, -1.0], rng)
        wall_k = wall + rng.normal(0, 0.01, wall.shape)
        cloud, m = _pad(np.concatenate([a, b, wall_k]))
        state, out = _perceive(cfg, state, cloud, m, pose)
        if k == 0:  # one frame: new tracks, nothing estimated yet
            assert np.all(np.asarray(out.velocities) == 0.0)
    out = jax.tree.map(np.asarray, out)
    pts, vel, ids = out.points[out.mask], out.velocities[out.mask], out.point_track_id[out.mask]
    on_a = np.linalg.norm(pts - [5.0, 1.0], axis=1) < 0.6
    on_b = np.linalg.norm(pts - [2.0, -1.0], axis=1) < 0.6
    on_wall = np.abs(pts[:, 1] - 5.0) < 0.2
    assert on_a.sum() > 3 and on_b.sum() > 3 and on_wall.sum() > 20
    np.testing.assert_allclose(vel[on_a].mean(0), [1.0, 0.0], atol=0.1)
    np.testing.assert_allclose(vel[on_b].mean(0), [-1.0, 0.0], atol=0.1)
    assert np.all(vel[on_wall] == 0.0)  # large structure is static
    assert len(set(ids[on_a])) == 1 and len(set(ids[on_b])) == 1 and ids[on_a][0] != ids[on_b][0]
    assert int(out.counters.n_tracks) == 3 and int(state.next_id) == 3  # a, b, wall: no re-births


def _arc(centre, r=0.5, n=12):
    """The near face of a disc seen from the origin (+x side hidden)."""
    a = np.linspace(-1.2, 1.2, n) + np.pi
    return np.asarray(centre)[None] + r * np.stack([np.cos(a), np.sin(a)], 1)


def test_split_clusters_by_claiming_tracks():
    rng = np.random.default_rng(3)
    a, b = _blob([4.0, 0.6], rng, n=10, r=0.3), _blob([4.0, -0.6], rng, n=10, r=0.3)
    far = _blob([9.0, 5.0], rng, n=10, r=0.3)
    pts = np.concatenate([a, b, far]).astype(np.float32)
    M = 40
    P_, m = _pad(pts, M)
    labels, _ = _dbscan(P_, m, 1.0, 3)
    labels = np.asarray(labels)
    assert labels[0] == labels[10] != labels[20]  # DBSCAN merges a and b (0.6 m apart)
    split = jax.jit(P.split_clusters, static_argnums=(5, 6))
    tracks = jnp.asarray([[4.0, 0.6], [4.0, -0.6], [9.0, 5.0], [0.0, 0.0]], jnp.float32)
    ok = jnp.asarray([True, True, True, False])
    new, added = map(np.asarray, split(P_, m, jnp.asarray(labels), tracks, ok, 1.0, 3))
    assert int(added) == 1
    assert len(set(new[:10])) == 1 and len(set(new[10:20])) == 1 and len(set(new[20:30])) == 1
    assert len({new[0], new[10], new[20]}) == 3
    assert sorted(set(new[:30])) == [0, 1, 2] and np.all(new[30:] == -1)  # consecutive, padding -1
    # DBSCAN order kept: the merged cluster (label 0) comes before the far one
    assert max(new[0], new[10]) < new[20]
    # one claiming track (or a track that may not claim): the clusters stay as DBSCAN made them
    for ok1 in ([True, False, True, False], [True, True, True, False]):
        t1 = tracks if ok1[1] is False else tracks.at[1].set([30.0, 30.0])
        same, added = map(np.asarray, split(P_, m, jnp.asarray(labels), t1, jnp.asarray(ok1), 1.0, 3))
        assert int(added) == 0
        np.testing.assert_array_equal(same, labels)
    # a track needs min_pts of the cluster's points within the radius to claim it
    _, added = map(np.asarray, split(P_, m, jnp.asarray(labels), tracks, ok, 0.35, 3))
    assert int(added) == 1  # at the blob centres, 0.35 m holds every blob point
    lone = tracks.at[1].set([4.0, -1.3])  # 0.4 m beyond b's far edge: no point of b within 0.35 m
    same, added = map(np.asarray, split(P_, m, jnp.asarray(labels), lone, ok, 0.35, 3))
    assert int(added) == 0
    np.testing.assert_array_equal(same, labels)


def _split_reference(pts, mask, labels, tracks, ok, radius, min_pts):
    """Loops over clusters and tracks: the partition step 6b describes (label values aside)."""
    new = np.full(len(pts), -1)
    keys = {}
    for c in sorted(set(labels[mask & (labels >= 0)])):
        idx = np.flatnonzero(mask & (labels == c))
        d2 = np.sum((pts[idx, None, :] - tracks[None]) ** 2, axis=-1)
        claims = [k for k in range(len(tracks)) if ok[k] and np.sum(d2[:, k] <= radius**2) >= min_pts]
        for i, row in zip(idx, d2):
            part = claims[int(np.argmin(row[claims]))] if len(claims) >= 2 else -1
            new[i] = keys.setdefault((c, part), len(keys))
    return new, len(keys) - len(set(labels[mask & (labels >= 0)]))


@pytest.mark.parametrize("seed", range(4))
def test_split_clusters_matches_a_loop_reference(seed):
    rng = np.random.default_rng(seed)
    M, K = 64, 8
    n = int(rng.integers(20, M))
    centres = rng.uniform(-4, 4, (5, 2))
    pts = np.zeros((M, 2), np.float32)
    pts[:n] = centres[rng.integers(0, 5, n)] + rng.normal(0, 0.6, (n, 2))
    mask = np.arange(M) < n
    labels = np.asarray(_dbscan(jnp.asarray(pts), jnp.asarray(mask), 1.0, 3)[0])
    tracks = (centres[rng.integers(0, 5, K)] + rng.normal(0, 0.5, (K, 2))).astype(np.float32)
    ok = rng.uniform(size=K) < 0.8
    split = jax.jit(P.split_clusters, static_argnums=(5, 6))
    new, added = map(np.asarray, split(jnp.asarray(pts), jnp.asarray(mask), jnp.asarray(labels),
                                       jnp.asarray(tracks), jnp.asarray(ok), 0.8, 3))
    ref, ref_added = _split_reference(pts, mask, labels, tracks, ok, 0.8, 3)
    assert ref_added > 0  # these scenes do split
    assert int(added) == ref_added
    assert adjusted_rand_score(ref[mask], new[mask]) == 1.0 or len(set(ref[mask])) <= 1
    np.testing.assert_array_equal(new == -1, ref == -1)
    # the same partition, numbered 0.. in order of first appearance by (DBSCAN label, track slot)
    assert sorted(set(new[new >= 0])) == list(range(len(set(ref[ref >= 0]))))


def test_split_keeps_two_merging_movers_apart():
    """Two movers close in until DBSCAN (eps = 1 m) merges them: without the split one track takes
    the merged cluster (its centre between them, its velocity a blend) and the other dies; with it
    both tracks keep their own velocity."""
    res = {}
    for radius in (0.0, 1.0):
        cfg = P.PerceptionConfig(split_radius=radius)
        state = P.init_state(cfg)
        for k in range(30):
            y = 1.6 - 0.035 * k  # each 0.35 m/s toward the other: merged from frame 19 (faces < 1 m apart)
            cloud, m = _pad(np.concatenate([_arc([5.0, y]), _arc([5.0, -y])]))
            state, out = _perceive(cfg, state, cloud, m, jnp.zeros(3))
        out = jax.tree.map(np.asarray, out)
        pts, vel = out.points[out.mask], out.velocities[out.mask]
        on_up = np.linalg.norm(pts - [5.0, y], axis=1) < np.linalg.norm(pts - [5.0, -y], axis=1)
        res[radius] = (vel[on_up].mean(0), vel[~on_up].mean(0), out.track_alive.sum(),
                       int(out.counters.n_split_added))
    up, down, n_alive, added = res[1.0]
    np.testing.assert_allclose(up, [0.0, -0.35], atol=0.05)
    np.testing.assert_allclose(down, [0.0, 0.35], atol=0.05)
    assert n_alive == 2 and added == 1
    up0, down0, n_alive0, added0 = res[0.0]
    assert n_alive0 == 1 and added0 == 0
    assert np.allclose(up0, down0)  # one velocity for both movers


def test_split_radius_must_not_be_negative():
    with pytest.raises(ValueError, match="split_radius"):
        P.PerceptionConfig(split_radius=-0.1)


def test_history_keeps_points_that_left_the_field_of_view():
    cfg = P.PerceptionConfig(history_len=10)
    rng = np.random.default_rng(1)
    state = P.init_state(cfg)
    blob = _blob([3.0, 0.0], rng)
    cloud, m = _pad(blob)
    state, out = _perceive(cfg, state, cloud, m, jnp.zeros(3))  # seen ahead (static)
    n_seen = int(out.counters.n_points)
    empty, em = _pad(np.zeros((0, 2)))
    # turn around: the blob is now behind the robot, outside the 180-degree view
    state, out = _perceive(cfg, state, empty, em, jnp.array([0.0, 0.0, np.pi]))
    hp = np.asarray(out.history_points)[np.asarray(out.history_mask)]
    assert hp.shape[0] == n_seen
    np.testing.assert_allclose(hp.mean(0), blob.mean(0), atol=0.1)
    # facing it again with nothing there: the view shows the space is free, history is pruned
    state, out = _perceive(cfg, state, empty, em, jnp.zeros(3))
    assert not np.asarray(out.history_mask).any()
    # ten frames later a remembered point is gone
    state = P.init_state(cfg)
    state, _ = _perceive(cfg, state, cloud, m, jnp.zeros(3))
    for _ in range(10):
        state, out = _perceive(cfg, state, empty, em, jnp.array([0.0, 0.0, np.pi]))
    assert np.asarray(out.history_mask).sum() == n_seen
    state, out = _perceive(cfg, state, empty, em, jnp.array([0.0, 0.0, np.pi]))
    assert not np.asarray(out.history_mask).any()


def _memory(out):
    out = jax.tree.map(np.asarray, out)
    return out.memory_points[out.memory_mask], out.memory_age[out.memory_mask]


def test_static_memory_outlives_the_history_and_forgets():
    H = 5
    cfg = P.PerceptionConfig(history_len=H, memory_len=64, memory_time=2.0, memory_cell=0.15)
    rng = np.random.default_rng(5)
    box = _blob([3.0, 0.5], rng, n=16)  # the same points every frame: a static obstacle
    state = P.init_state(cfg)
    for k in range(8):
        mover = _blob([2.0 + 0.1 * k, -2.0], rng)  # 1 m/s along x
        cloud, m = _pad(np.concatenate([box, mover]))
        state, out = _perceive(cfg, state, cloud, m, jnp.zeros(3))
    o = jax.tree.map(np.asarray, out)
    on_box = np.linalg.norm(o.points - [3.0, 0.5], axis=1) < 0.5
    moving = o.mask & ~on_box
    assert np.all(o.velocities[o.mask & on_box] == 0.0)
    assert np.all(np.linalg.norm(o.velocities[moving], axis=1) > 0.3)
    last = o.points[o.mask & on_box]
    cells = {tuple(c) for c in np.floor(last / cfg.memory_cell).astype(int)}
    empty, em = _pad(np.zeros((0, 2)))
    behind = jnp.array([0.0, 0.0, np.pi])
    for age in range(1, H + 1):  # the history holds the last frame; the memory is still empty
        state, out = _perceive(cfg, state, empty, em, behind)
        assert np.asarray(out.history_mask).sum() == int(o.mask.sum())
        assert _memory(out)[0].shape[0] == 0
    state, out = _perceive(cfg, state, empty, em, behind)  # age H + 1: out of the history ...
    assert not np.asarray(out.history_mask).any()
    mem, mem_age = _memory(out)  # ... into the memory: the static points only, one per cell
    assert mem.shape[0] == len(cells)
    assert {tuple(c) for c in np.floor(mem / cfg.memory_cell).astype(int)} == cells
    assert np.all(np.min(np.linalg.norm(mem[:, None] - last[None], axis=2), axis=1) < 1e-5)
    assert np.all(mem_age == H + 1)
    snapshot = state
    for _ in range(int(round(cfg.memory_time / cfg.dt)) - H - 1):  # kept memory_time ...
        state, out = _perceive(cfg, state, empty, em, behind)
    assert _memory(out)[0].shape[0] == len(cells) and np.all(_memory(out)[1] == 20)
    state, out = _perceive(cfg, state, empty, em, behind)  # ... after the last sighting
    assert _memory(out)[0].shape[0] == 0
    # seen again with nothing there: pruned like the history; far from the robot: forgotten
    assert _memory(_perceive(cfg, snapshot, empty, em, jnp.zeros(3))[1])[0].shape[0] == 0
    far = jnp.array([20.0, 0.0, np.pi])
    assert _memory(_perceive(cfg, snapshot, empty, em, far)[1])[0].shape[0] == 0
    # without the memory the same frames leave nothing at age H + 1
    cfg0 = dataclasses.replace(cfg, memory_len=0)
    state0 = P.init_state(cfg0)
    for _ in range(8):
        state0, _ = _perceive(cfg0, state0, *_pad(box), jnp.zeros(3))
    for _ in range(H + 1):
        state0, out0 = _perceive(cfg0, state0, empty, em, behind)
    assert not np.asarray(out0.history_mask).any() and out0.memory_points.shape == (0, 2)


def test_static_memory_takes_slow_tracks_only_when_asked_where_they_were_seen():
    H = 3
    rng = np.random.default_rng(6)
    shape = _blob([0.0, 0.0], rng, n=16)
    empty, em = _pad(np.zeros((0, 2)))
    for max_speed, expect in ((0.1, False), (0.5, True)):
        cfg = P.PerceptionConfig(history_len=H, memory_len=64, memory_max_speed=max_speed)
        state = P.init_state(cfg)
        for k in range(30):  # 0.25 m/s along y: reported as moving, slower than 0.5 m/s
            state, out = _perceive(cfg, state, *_pad(shape + [3.0, 0.025 * k]), jnp.zeros(3))
        o = jax.tree.map(np.asarray, out)
        speed = np.linalg.norm(o.velocities[o.mask], axis=1)
        assert np.all((speed > 0.15) & (speed < 0.35))
        last = o.points[o.mask]
        for _ in range(H + 1):
            state, out = _perceive(cfg, state, empty, em, jnp.array([0.0, 0.0, np.pi]))
        mem, _ = _memory(out)
        assert (mem.shape[0] > 0) == expect
        if expect:  # where it was seen, not where its velocity took it since
            assert np.all(np.min(np.linalg.norm(mem[:, None] - last[None], axis=2), axis=1) < 1e-4)


def test_static_memory_full_replaces_the_oldest():
    # a 90-degree view, so that one heading (+y) sees neither wall
    cfg = P.PerceptionConfig(history_len=1, memory_len=6, memory_cell=0.2, smooth_sigma=0.0,
                             fov_half_angle=np.pi / 4)
    wall = np.stack([np.full(10, 3.0), np.linspace(-1.0, 1.0, 10)], 1)  # 10 cells, 3 m ahead
    empty, em = _pad(np.zeros((0, 2)))
    heading = lambda th: jnp.array([0.0, 0.0, th])  # noqa: E731
    state = P.init_state(cfg)
    for _ in range(4):  # wall A at x = 3
        state, _ = _perceive(cfg, state, *_pad(wall), heading(0.0))
    for _ in range(2):
        state, out = _perceive(cfg, state, empty, em, heading(np.pi / 2))
    mem, age = _memory(out)
    assert mem.shape[0] == 6 and np.all(np.abs(mem[:, 0] - 3.0) < 0.05)  # full of wall A
    for _ in range(4):  # wall B at x = -3; wall A, behind, stays in the memory
        state, out = _perceive(cfg, state, *_pad(wall), heading(np.pi))
    mem, age = _memory(out)
    assert mem.shape[0] == 6 and np.all(np.abs(mem[:, 0] - 3.0) < 0.05) and np.all(age == 6)
    for _ in range(2):
        state, out = _perceive(cfg, state, empty, em, heading(np.pi / 2))
    mem, age = _memory(out)
    assert mem.shape[0] == 6 and np.all(np.abs(mem[:, 0] + 3.0) < 0.05)  # the newer replaced them
    assert np.all(age == 2)


def test_static_memory_config_errors():
    with pytest.raises(ValueError, match="history_len"):
        P.PerceptionConfig(memory_len=8, history_len=0)
    for key in ("memory_time", "memory_cell", "memory_range"):
        with pytest.raises(ValueError, match=key):
            P.PerceptionConfig(memory_len=8, **{key: 0.0})
    with pytest.raises(ValueError, match="memory_len"):
        P.PerceptionConfig(memory_len=-1)


def test_coasting_movers_go_on_at_their_velocity_out_of_view_and_are_forgotten():
    """Step 12: a mover's points that the history drops out of view keep moving at the
    velocity they were seen with (the same constant-velocity advance as the history), static
    points never coast, and a coasting point is forgotten after ``coast_time`` or in view."""
    H = 4
    cfg = P.PerceptionConfig(history_len=H, coast_len=64, coast_time=1.5, process_noise=0.5)
    rng = np.random.default_rng(7)
    box = _blob([3.0, 2.0], rng, n=16)  # static
    state = P.init_state(cfg)
    for k in range(25):  # a mover at 1 m/s along x
        cloud, m = _pad(np.concatenate([box, _blob([2.0 + 0.1 * k, -1.0], rng)]))
        state, out = _perceive(cfg, state, cloud, m, jnp.zeros(3))
    o = jax.tree.map(np.asarray, out)
    moving = o.mask & (np.linalg.norm(o.velocities, axis=1) > 0)
    assert 5 < moving.sum() < o.mask.sum()
    assert np.all(np.linalg.norm(o.velocities[moving], axis=1) > 0.3)
    seen, v_seen = o.points[moving], o.velocities[moving]
    empty, em = _pad(np.zeros((0, 2)))
    behind = jnp.array([0.0, 0.0, np.pi])
    for _ in range(H):  # still in the history: nothing coasts yet
        state, out = _perceive(cfg, state, empty, em, behind)
        assert not np.asarray(out.coast_mask).any()
    for age in range(H + 1, int(round(cfg.coast_time / cfg.dt)) + 1):
        state, out = _perceive(cfg, state, empty, em, behind)
        c = jax.tree.map(np.asarray, out)
        pts, vel = c.coast_points[c.coast_mask], c.coast_velocities[c.coast_mask]
        assert 0 < pts.shape[0] <= moving.sum() and np.all(c.coast_age[c.coast_mask] == age)
        assert not c.history_mask.any()
        # each coasting point is a moving point of the last frame advanced by age dt v
        d = np.linalg.norm(pts[:, None] - (seen + age * cfg.dt * v_seen)[None], axis=2)
        assert np.all(np.min(d, axis=1) < 1e-4)
        np.testing.assert_allclose(vel, v_seen[np.argmin(d, axis=1)])
        assert np.all(np.linalg.norm(pts - [3.0, 2.0], axis=1) > 0.8)  # the box does not coast
    snapshot = state
    state, out = _perceive(cfg, state, empty, em, behind)  # coast_time after the last sighting
    assert not np.asarray(out.coast_mask).any()
    # in view with nothing there: forgotten, like the history
    assert not np.asarray(_perceive(cfg, snapshot, empty, em, jnp.zeros(3))[1].coast_mask).any()
    # far from the robot: forgotten
    far = jnp.array([20.0, 0.0, np.pi])
    assert not np.asarray(_perceive(cfg, snapshot, empty, em, far)[1].coast_mask).any()
    # off: no slots
    assert P.init_state(dataclasses.replace(cfg, coast_len=0)).coast_points.shape == (0, 2)


def test_coasting_skips_points_slower_than_coast_min_speed():
    H = 3
    rng = np.random.default_rng(8)
    shape = _blob([0.0, 0.0], rng, n=16)
    empty, em = _pad(np.zeros((0, 2)))
    for min_speed, expect in ((0.3, False), (0.1, True)):
        cfg = P.PerceptionConfig(history_len=H, coast_len=64, coast_min_speed=min_speed)
        state = P.init_state(cfg)
        for k in range(30):  # 0.2 m/s along y: reported as moving, slower than 0.3 m/s
            state, out = _perceive(cfg, state, *_pad(shape + [3.0, 0.02 * k]), jnp.zeros(3))
        o = jax.tree.map(np.asarray, out)
        speed = np.linalg.norm(o.velocities[o.mask], axis=1)
        assert np.all((speed > 0.1) & (speed < 0.3))
        for _ in range(H + 1):
            state, out = _perceive(cfg, state, empty, em, jnp.array([0.0, 0.0, np.pi]))
        assert bool(np.asarray(out.coast_mask).any()) == expect


def test_coasting_config_errors():
    with pytest.raises(ValueError, match="history_len"):
        P.PerceptionConfig(coast_len=8, history_len=0)
    for key in ("coast_time", "coast_min_speed"):
        with pytest.raises(ValueError, match=key):
            P.PerceptionConfig(coast_len=8, **{key: 0.0})
    with pytest.raises(ValueError, match="coast_len"):
        P.PerceptionConfig(coast_len=-1)


def test_moving_history_points_are_advanced():
    cfg = P.PerceptionConfig(process_noise=0.5)
    rng = np.random.default_rng(2)
    state = P.init_state(cfg)
    for k in range(25):
        cloud, m = _pad(_blob([2.0 + 0.1 * k, -1.0], rng))
        state, out = _perceive(cfg, state, cloud, m, jnp.zeros(3))
    # the robot turns away; the obstacle's remembered points keep moving with it
    empty, em = _pad(np.zeros((0, 2)))
    for _ in range(5):
        state, out = _perceive(cfg, state, empty, em, jnp.array([0.0, 0.0, np.pi]))
    hp = np.asarray(out.history_points)
    hm = np.asarray(out.history_mask)
    age = np.asarray(out.history_age)
    newest = hm & (age == 5)  # the last frame the obstacle was seen (k = 24)
    assert newest.sum() > 5
    # 5 frames later the true centre is at x = 2 + 0.1 * 29
    np.testing.assert_allclose(hp[newest].mean(0), [2.0 + 0.1 * 29, -1.0], atol=0.15)


def test_bad_input_nan_inf_empty_and_cap():
    cfg = P.PerceptionConfig(max_points=32)
    state = P.init_state(cfg)
    pts = np.stack([np.full(20, 2.0), np.linspace(-2.0, 2.0, 20)], 1)  # 0.21 m apart: 20 voxels
    pts[3] = np.nan
    pts[7] = [np.inf, 1.0]
    cloud, m = _pad(pts, 64)
    state, out = _perceive(cfg, state, cloud, m, jnp.zeros(3))
    assert int(out.counters.n_nonfinite) == 2
    assert np.all(np.isfinite(np.asarray(out.points)))
    assert int(out.counters.n_points) == 18
    # empty cloud: no tracks, no error
    empty, em = _pad(np.zeros((0, 2)), 64)
    s0, out = _perceive(cfg, P.init_state(cfg), empty, em, jnp.zeros(3))
    assert int(out.counters.n_tracks) == 0 and not np.asarray(out.mask).any()
    # too many points: downsampled to the cap, with a counter
    many = np.stack(np.meshgrid(np.arange(10) * 0.5 + 1, np.arange(10) * 0.5 - 2), -1).reshape(-1, 2)
    cloud, m = _pad(many, 128)
    _, out = _perceive(cfg, P.init_state(cfg), cloud, m, jnp.zeros(3))
    assert int(out.counters.n_voxels) == 100
    assert int(out.counters.n_capped) == 100 - 32 and int(out.counters.n_points) == 32
    kept = np.asarray(out.points)[np.asarray(out.mask)]
    far = np.linalg.norm(many, axis=1)
    assert np.linalg.norm(kept, axis=1).max() <= np.sort(far)[31] + 0.06  # the nearest are kept


def test_3d_cloud_height_band_and_voxels():
    cfg = P.PerceptionConfig(max_points=64, height_min=0.1, height_max=1.5, voxel_size=0.2,
                             sensor_offset=(0.0, 0.0, 0.5), smooth_sigma=0.0)
    rng = np.random.default_rng(4)
    n = 3000  # > the pairwise-dedup size: the dense grid path
    xy = rng.uniform([1.0, -1.0], [3.0, 1.0], (n, 2))
    z = rng.uniform(-1.0, 2.0, n)  # sensor frame; robot height z + 0.5
    cloud = jnp.asarray(np.concatenate([xy, z[:, None]], 1).astype(np.float32))
    state, out = _perceive(cfg, P.init_state(cfg), cloud, jnp.ones(n, bool), jnp.array([10.0, 5.0, 0.3]))
    in_band = ((z + 0.5) >= 0.1) & ((z + 0.5) <= 1.5)
    assert int(out.counters.n_out_of_band) == int((~in_band).sum())
    # reference voxel count: distinct world columns of the in-band points
    c, s = np.cos(0.3), np.sin(0.3)
    w = np.array([10.0, 5.0]) + xy @ np.array([[c, s], [-s, c]])
    cols = {tuple(v) for v in np.floor(w[in_band] / 0.2).astype(int)}
    assert int(out.counters.n_voxels) == len(cols)
    assert int(out.counters.n_points) == min(64, len(cols))
    pts = np.asarray(out.points)[np.asarray(out.mask)]
    assert np.all(np.linalg.norm(pts - [10.0, 5.0], axis=1) < 3.2)


def test_wrong_shapes_raise():
    cfg = P.PerceptionConfig()
    st = P.init_state(cfg)
    with pytest.raises(ValueError, match="shape"):
        P.perceive(cfg, st, jnp.zeros((10, 4)), jnp.ones(10, bool), jnp.zeros(3))
    with pytest.raises(ValueError, match="cloud_mask"):
        P.perceive(cfg, st, jnp.zeros((10, 2)), jnp.ones(9, bool), jnp.zeros(3))
    with pytest.raises(ValueError, match="pose"):
        P.perceive(cfg, st, jnp.zeros((10, 2)), jnp.ones(10, bool), jnp.zeros(2))
    with pytest.raises(ValueError, match="shape"):
        P.pad_points(np.zeros((5, 5)), 16)
    with pytest.raises(ValueError):
        P.PerceptionConfig(max_points=0)
    pts, m, n_sub = P.pad_points(np.ones((40, 2)), 16)
    assert pts.shape == (16, 2) and m.all() and n_sub == 24
    pts, m, n_sub = P.pad_points([], 16)
    assert pts.shape == (16, 2) and not m.any() and n_sub == 0


def test_pad_points_keeps_the_nearest_eligible():
    """Beyond max_n: the nearest eligible rows, in input order; ineligible ones only fill up."""
    rng = np.random.default_rng(0)
    far = rng.uniform(30, 40, (5000, 2))
    near = rng.uniform(1, 3, (20, 2))
    pts = np.concatenate([far[:2500], near, far[2500:]])
    out, m, n_sub, rows = P.pad_points(pts, 64, return_rows=True)
    assert n_sub == len(pts) - 64 and m.all() and np.all(np.diff(rows) > 0)
    assert set(range(2500, 2520)) <= set(rows.tolist())
    d = np.hypot(*pts.T)
    assert d[rows].max() <= np.delete(d, rows).min()
    # masked-out and ineligible rows go last
    mask = np.ones(len(pts), bool)
    mask[2500:2510] = False
    eligible = np.hypot(*pts.T) < 50
    rows = P.pad_points(pts, 64, mask, eligible=eligible, return_rows=True)[3]
    assert not set(range(2500, 2510)) & set(rows.tolist())
    assert set(range(2510, 2520)) <= set(rows.tolist()) and eligible[rows].all()
    # origin: distances from the robot for world-frame points
    rows = P.pad_points(pts + 100.0, 64, origin=(100.0, 100.0), return_rows=True)[3]
    assert set(range(2500, 2520)) <= set(rows.tolist())


def test_mfneupan_input_keeps_near_obstacles_of_a_3d_cloud():
    """A 3-D cloud of near ground returns and far clutter: the obstacle's in-band points survive
    the input cap (MfNeuPAN's boundary, :func:`multiframe._pad_input`)."""
    from mfneupan_jax import multiframe as MF

    cfg = P.PerceptionConfig()
    rng = np.random.default_rng(1)
    ground = np.c_[rng.uniform(0.5, 3, (4000, 2)), np.full(4000, -0.01)]  # below height_min
    r, a = rng.uniform(6, 9, 4000), rng.uniform(-np.pi / 2, np.pi / 2, 4000)
    clutter = np.c_[r * np.cos(a), r * np.sin(a), rng.uniform(0.2, 1.5, 4000)]
    obstacle = np.c_[np.full(30, 4.0), np.linspace(-1, 1, 30), np.full(30, 0.5)]
    cloud = np.concatenate([ground, clutter, obstacle])
    pts, m, n_sub, rows = MF._pad_input(cfg, 128, cloud, None, np.zeros(3), "sensor")
    assert n_sub == len(cloud) - 128
    assert set(range(8000, 8030)) <= set(rows.tolist())
    assert not (rows < 4000).any()  # ground rows are outside the height band
    with pytest.raises(ValueError, match="world-frame"):
        MF._pad_input(cfg, 128, cloud, None, np.zeros(3), "world")


def test_no_recompile_when_point_count_changes():
    cfg = P.PerceptionConfig()
    f = jax.jit(P.perceive, static_argnums=0)
    state = P.init_state(cfg)
    rng = np.random.default_rng(5)
    sizes = []
    for n in (0, 5, 37, 100):
        cloud, m = _pad(rng.uniform(-5, 5, (n, 2)), 100)
        state, _ = f(cfg, state, cloud, m, jnp.zeros(3))
        sizes.append(f._cache_size())  # (the cache is shared with other jits of perceive)
    assert sizes[0] >= 1 and len(set(sizes)) == 1


def test_vmap_over_64_frames():
    cfg = P.PerceptionConfig(max_points=64, max_tracks=8, max_clusters=8)
    rng = np.random.default_rng(6)
    B, N = 64, 64
    clouds = np.zeros((B, N, 2), np.float32)
    masks = np.zeros((B, N), bool)
    for b in range(B):
        n = int(rng.integers(0, N))
        clouds[b, :n] = rng.uniform(-6, 6, (n, 2))
        masks[b, :n] = True
    poses = jnp.asarray(rng.uniform(-1, 1, (B, 3)).astype(np.float32))
    states = jax.vmap(lambda _: P.init_state(cfg))(jnp.arange(B))
    f = jax.jit(jax.vmap(P.perceive, in_axes=(None, 0, 0, 0, 0)), static_argnums=0)
    st_b, out_b = f(cfg, states, jnp.asarray(clouds), jnp.asarray(masks), poses)
    assert out_b.points.shape == (B, 64, 2)
    for b in (0, 17, 63):
        _, out = _perceive(cfg, P.init_state(cfg), jnp.asarray(clouds[b]), jnp.asarray(masks[b]), poses[b])
        np.testing.assert_array_equal(np.asarray(out_b.labels[b]), np.asarray(out.labels))
        np.testing.assert_allclose(np.asarray(out_b.points[b]), np.asarray(out.points), atol=1e-5)


def test_scan_to_points():
    ranges = np.array([1.0, 10.0, np.nan, 2.0])
    angles = np.array([0.0, 0.5, 1.0, np.pi / 2])
    pts, m = P.scan_to_points(ranges, angles, range_max=10.0)
    np.testing.assert_array_equal(m, [True, False, False, True])
    np.testing.assert_allclose(pts[m], [[1.0, 0.0], [0.0, 2.0]], atol=1e-6)


def _scan_circle(pose, centre, radius, n=100):
    ang = np.linspace(-np.pi / 2, np.pi / 2, n)
    d = np.stack([np.cos(pose[2] + ang), np.sin(pose[2] + ang)], 1)
    rel = np.asarray(centre) - pose[:2]
    proj = d @ rel
    disc = proj**2 - (rel @ rel - radius**2)
    r = np.where((disc > 0) & (proj > 0), proj - np.sqrt(np.maximum(disc, 0)), np.inf)
    hit = np.isfinite(r) & (r < 10)
    world = pose[:2] + r[hit, None] * d[hit]
    c, s = np.cos(pose[2]), np.sin(pose[2])
    w = world - pose[:2]
    return np.stack([c * w[:, 0] + s * w[:, 1], -s * w[:, 0] + c * w[:, 1]], 1)  # robot frame


@pytest.mark.parametrize("obstacle_velocity", [(0.0, 0.0), (0.0, -0.8)])
def test_registration_velocity_is_robust_to_the_viewpoint(obstacle_velocity):
    """The robot drives past a 1 m circle at 3 m/s: the visible arc slides around the circle, so
    its centroid moves although the circle does not (or moves differently)."""
    v_obs = np.asarray(obstacle_velocity)
    errs = {}
    for icp in (0, 1, 3):
        cfg = P.PerceptionConfig(icp_iterations=icp, static_speed=0.0)
        state = P.init_state(cfg)
        e = []
        for k in range(30):
            pose = np.array([0.3 * k, 0.0, 0.0])
            centre = np.array([9.0, 3.0]) + k * cfg.dt * v_obs
            cloud, m = _pad(_scan_circle(pose, centre, 1.0))
            state, out = _perceive(cfg, state, cloud, m, jnp.asarray(pose, jnp.float32))
            if k >= 10:
                v = np.asarray(out.velocities)[np.asarray(out.mask)]
                e.append(np.linalg.norm(v.mean(0) - v_obs))
        errs[icp] = float(np.mean(e))
    print(errs)
    for icp in (1, 3):  # one iteration (the default) is nearly as good as three
        assert errs[icp] < 0.25
        # 0.75, not 0.6: the registration covariance leaves the poorly observed tangential
        # component of a small arc to the centroid (moving case: 0.069 vs 0.096 m/s centroid only)
        assert errs[icp] < 0.75 * errs[0]


def _icp_one_track(cfg, prev, cur, v_pred):
    M = 64

    def pad(x):
        out = np.zeros((M, 2), np.float32)
        out[: len(x)] = x
        m = np.zeros(M, bool)
        m[: len(x)] = True
        return jnp.asarray(out), jnp.asarray(m)

    p, pm = pad(cur)
    q, qm = pad(prev)
    labels = jnp.where(pm, 0, -1).astype(jnp.int32)
    prev_id = jnp.where(qm, 7, -1).astype(jnp.int32)
    return P.icp_velocity(cfg, p, pm, labels, jnp.array([0]), jnp.array([7]),
                          jnp.asarray([v_pred], jnp.float32), q, qm, prev_id)


def test_registration_covariance_follows_the_constrained_directions():
    """A straight face (points on x = 5) sliding along itself: the registration constrains only
    the normal (x) component, so its measurement covariance must be ``icp_velocity_noise^2`` in
    x and much larger in y (the y estimate is just the prediction); an L-shaped corner
    constrains both and gets about ``icp_velocity_noise^2`` in both (closed form of the docstring)."""
    cfg = P.PerceptionConfig()
    s2 = cfg.icp_velocity_noise**2
    ys = np.linspace(-1.0, 1.0, 21)
    face = np.stack([np.full_like(ys, 5.0), ys], 1)
    v_true = np.array([-0.5, 1.0])
    v, ok, cov = _icp_one_track(cfg, face, face + cfg.dt * v_true, (-0.5, 0.0))
    v, cov = np.asarray(v)[0], np.asarray(cov)[0]
    assert bool(np.asarray(ok)[0])
    n = len(ys)
    np.testing.assert_allclose(cov, s2 * (n / 2) * np.diag([1 / (n + cfg.icp_prior), 1 / cfg.icp_prior]), rtol=1e-4)
    assert cov[1, 1] > 10 * cov[0, 0]
    assert abs(v[0] - v_true[0]) < 0.05  # the observed normal component
    corner = np.concatenate([face, np.stack([5.0 + (ys + 1.0) / 2, np.full_like(ys, 1.0)], 1)[1:]])
    _, _, cov_c = _icp_one_track(cfg, corner, corner + cfg.dt * v_true, (0.0, 0.0))
    ev = np.linalg.eigvalsh(np.asarray(cov_c)[0])
    assert ev.max() < 2.0 * s2 and ev.min() > 0.5 * s2


def test_true_velocities_oracle_replaces_only_the_point_velocities():
    """``true_velocities`` (simulation-only ablation): each kept point carries its input row's
    velocity (non-finite -> 0), also in the history; clustering and tracking are unchanged."""
    cfg = P.PerceptionConfig()
    rng = np.random.default_rng(1)
    s_est = s_tv = P.init_state(cfg)
    pose = jnp.zeros(3)
    for k in range(6):
        a = _blob([3.0 + 0.1 * k, 1.0], rng)
        b = _blob([5.0, -2.0], rng)
        pts = np.concatenate([a, b])
        tv = np.concatenate([np.tile([1.0, 0.0], (len(a), 1)), np.tile([0.0, 0.0], (len(b), 1))])
        tv[3] = np.nan
        cloud, m = _pad(pts)
        tv_pad = np.zeros((128, 2), np.float32)
        tv_pad[: len(tv)] = tv
        s_est, o_est = _perceive(cfg, s_est, cloud, m, pose)
        s_tv, o_tv = _perceive(cfg, s_tv, cloud, m, pose, jnp.asarray(tv_pad))
    o_est, o_tv = jax.tree.map(np.asarray, (o_est, o_tv))
    src = o_tv.source_index[o_tv.mask]
    expect = np.nan_to_num(tv[src], nan=0.0)
    expect[np.isnan(tv[src]).any(1)] = 0.0
    np.testing.assert_array_equal(o_tv.velocities[o_tv.mask], expect)
    np.testing.assert_array_equal(o_tv.labels, o_est.labels)
    np.testing.assert_array_equal(o_tv.point_track_id, o_est.point_track_id)
    np.testing.assert_allclose(o_tv.track_positions, o_est.track_positions)
    hist = np.asarray(s_tv.history_velocities[0])[np.asarray(s_tv.history_mask[0])]
    np.testing.assert_array_equal(hist, o_tv.velocities[o_tv.mask])
    with pytest.raises(ValueError, match="true_velocities"):
        P.perceive(cfg, s_tv, cloud, m, pose, jnp.zeros((5, 2)))
