"""Tracking of cluster centres: a constant-velocity Kalman filter per track, greedy nearest-
neighbour association, the registration (ICP) velocity measurement and the smoothed velocity.

Shapes are static: ``K = max_tracks`` track slots (:class:`Tracks`), ``C`` cluster centres with a
validity mask, ``M`` points. Used by :func:`mfneupan_jax.perception.perceive` (steps 8 and 8b
of its pipeline, where the model and the association are written out).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

if TYPE_CHECKING:
    from mfneupan_jax.perception import PerceptionConfig

__all__ = ["Tracks", "kalman_matrices", "kalman_predict", "kalman_update", "kalman_update_velocity",
           "icp_velocity", "associate", "init_tracks", "update_tracks", "reported_velocity"]


class Tracks(NamedTuple):
    """``K`` track slots (world frame). ``alive`` marks used slots."""

    x: jax.Array  # (K, 4) Kalman state [px, py, vx, vy]
    P: jax.Array  # (K, 4, 4) covariance
    v_hat: jax.Array  # (K, 2) exponentially smoothed velocity
    alive: jax.Array  # (K,) bool
    misses: jax.Array  # (K,) int32 consecutive unmatched frames
    hits: jax.Array  # (K,) int32 matched frames since birth
    track_id: jax.Array  # (K,) int32 unique id (-1 when dead)
    static: jax.Array  # (K,) bool: its cluster was static in the last matched frame



def kalman_matrices(dt: float, process_noise: float, measurement_noise: float):
    """``F (4, 4), Q (4, 4), R (2, 2)`` of the constant-velocity model (module docstring)."""
    I2 = np.eye(2)
    F = np.block([[I2, dt * I2], [np.zeros((2, 2)), I2]])
    q = process_noise**2
    Q = q * np.block([[dt**4 / 4 * I2, dt**3 / 2 * I2], [dt**3 / 2 * I2, dt**2 * I2]])
    R = measurement_noise**2 * I2
    return (jnp.asarray(F, jnp.float32), jnp.asarray(Q, jnp.float32), jnp.asarray(R, jnp.float32))


def kalman_predict(x, P, F, Q):
    """One predict step for a single track: ``x (4,), P (4, 4)``."""
    return F @ x, F @ P @ F.T + Q


def kalman_update(x, P, z, R):
    """One update with position measurement ``z (2,)`` (``H = [I, 0]``); 2x2 inverse in closed form."""
    S = P[:2, :2] + R
    det = S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]
    S_inv = jnp.stack([jnp.stack([S[1, 1], -S[0, 1]]), jnp.stack([-S[1, 0], S[0, 0]])]) / det
    G = P[:, :2] @ S_inv  # (4, 2)
    x = x + G @ (z - x[:2])
    P = P - G @ P[:2, :]
    return x, 0.5 * (P + P.T)


def _outer_dot(a, b):
    """``a @ b.T`` for ``(n, 2)``, ``(m, 2)`` as two broadcasts (a K=2 dot is slow on CPU)."""
    return a[:, 0:1] * b[None, :, 0] + a[:, 1:2] * b[None, :, 1]


def kalman_update_velocity(x, P, zv, Rv):
    """Update with a velocity measurement ``zv (2,)`` (``H_v = [0, I]``)."""
    S = P[2:, 2:] + Rv
    det = S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]
    S_inv = jnp.stack([jnp.stack([S[1, 1], -S[0, 1]]), jnp.stack([-S[1, 0], S[0, 0]])]) / det
    G = P[:, 2:] @ S_inv
    x = x + G @ (zv - x[2:])
    P = P - G @ P[2:, :]
    return x, 0.5 * (P + P.T)


def icp_velocity(cfg: "PerceptionConfig", points, mask, labels, match, track_id, v_pred,
                 prev_points, prev_mask, prev_track_id):
    """Registration velocity of each matched track (module docstring, step 8b).

    Args:
      points: ``(M, 2)`` current points (world), mask, DBSCAN labels ``(M,)``.
      match: ``(K,)`` cluster of each track (-1 unmatched); track_id ``(K,)``; v_pred ``(K, 2)``.
      prev_points, prev_mask, prev_track_id: the previous frame's points and their track ids.

    Returns:
      ``(velocity (K, 2), ok (K,) bool, cov (K, 2, 2))``; ``cov`` is the measurement covariance
      ``icp_velocity_noise^2 (n / 2) (sum n n^T + icp_prior I)^-1`` (``n`` registered points):
      ``icp_velocity_noise^2 I`` when the normals cover all directions, large along a direction
      no normal constrains (the tangent of a single straight face, where the registration only
      echoes the predicted motion and must not pin the Kalman velocity to it).
    """
    dt = cfg.dt
    own = (labels[:, None] == match[None, :]) & (match[None, :] >= 0) & mask[:, None]  # (M, K)
    has = jnp.any(own, axis=1)
    slot = jnp.argmax(own, axis=1)
    cur_id = jnp.where(has, track_id[slot], -1)
    same = (cur_id[:, None] == prev_track_id[None, :]) & (cur_id[:, None] >= 0) & prev_mask[None, :]
    # normals of the previous scan: perpendicular to the nearest same-track neighbour
    Mp = prev_points.shape[0]
    q2 = jnp.sum(prev_points * prev_points, axis=-1)
    pd2 = q2[:, None] + q2[None, :] - 2.0 * _outer_dot(prev_points, prev_points)
    psame = (prev_track_id[:, None] == prev_track_id[None, :]) & prev_mask[None, :] & ~jnp.eye(Mp, dtype=bool)
    nb = jnp.argmin(jnp.where(psame, pd2, jnp.inf), axis=1)
    tang = prev_points[nb] - prev_points
    tang = tang / jnp.maximum(jnp.sqrt(jnp.sum(tang * tang, axis=-1)), 1e-6)[:, None]
    normal = jnp.stack([-tang[:, 1], tang[:, 0]], axis=-1)  # (M', 2)
    # |p_i - q_j - t_i|^2 = |p_i - q_j|^2 - 2 (p_i - q_j).t_i + |t_i|^2, without (M, M', 2) arrays
    p2 = jnp.sum(points * points, axis=-1)
    D0 = p2[:, None] + q2[None, :] - 2.0 * _outer_dot(points, prev_points)
    D0 = jnp.where(same, D0, jnp.inf)
    trim2 = cfg.icp_trim * cfg.icp_trim
    ownf = own.astype(jnp.float32)
    lam = jnp.float32(cfg.icp_prior)

    def body(_, carry):
        t, _ = carry
        ti = t[slot]  # (M, 2)
        cross = jnp.sum(points * ti, axis=-1)[:, None] - _outer_dot(ti, prev_points)  # (p_i - q_j) . t_i
        d2 = D0 - 2.0 * cross + jnp.sum(ti * ti, axis=-1)[:, None]
        j = jnp.argmin(d2, axis=1)
        ok = jnp.take_along_axis(d2, j[:, None], axis=1)[:, 0] <= trim2
        r = points - prev_points[j] - ti  # residual at t
        n = normal[j]  # (M, 2)
        nr = jnp.sum(n * r, axis=-1)
        w = ownf * ok.astype(jnp.float32)[:, None]  # (M, K)
        cnt = jnp.sum(w, axis=0)
        # point-to-line step: (sum n n^T + lam I) dt = sum n n^T r   (lam: pull toward t)
        nn = (n[:, :, None] * n[:, None, :]).reshape(-1, 4)
        A = (w.T @ nn).reshape(-1, 2, 2) + lam * jnp.eye(2, dtype=jnp.float32)[None]
        b = w.T @ (n * nr[:, None])  # (K, 2)
        det = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0]
        step = jnp.stack([A[:, 1, 1] * b[:, 0] - A[:, 0, 1] * b[:, 1],
                          -A[:, 1, 0] * b[:, 0] + A[:, 0, 0] * b[:, 1]], axis=-1) / det[:, None]
        return t + step, cnt, A

    t0 = v_pred * dt
    K = match.shape[0]
    init = (t0, jnp.zeros((K,), jnp.float32), jnp.zeros((K, 2, 2), jnp.float32))
    t, cnt, A = lax.fori_loop(0, cfg.icp_iterations, lambda i, c: body(i, c[:2]), init)
    det = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0]
    inv = jnp.stack([jnp.stack([A[:, 1, 1], -A[:, 0, 1]], -1),
                     jnp.stack([-A[:, 1, 0], A[:, 0, 0]], -1)], -2) / jnp.maximum(det, 1e-12)[:, None, None]
    scale = jnp.float32(cfg.icp_velocity_noise**2) * 0.5 * jnp.maximum(cnt, 1.0)
    cov = scale[:, None, None] * inv
    return t / dt, (match >= 0) & (cnt >= cfg.icp_min_points), cov


def associate(track_pos, track_alive, centres, centre_valid, gate: float):
    """Greedy global nearest neighbour: repeatedly match the closest (track, cluster) pair within ``gate``.

    Returns:
      ``match: (K,) int32`` cluster index per track, -1 unmatched.
    """
    K, C = track_pos.shape[0], centres.shape[0]
    dx = track_pos[:, None, 0] - centres[None, :, 0]
    dy = track_pos[:, None, 1] - centres[None, :, 1]
    d = jnp.sqrt(dx * dx + dy * dy)
    ok = track_alive[:, None] & centre_valid[None, :] & (d <= gate)
    cost = jnp.where(ok, d, jnp.inf)

    def body(carry):
        cost, match, _ = carry
        flat = jnp.argmin(cost)
        k, c = flat // C, flat % C
        found = jnp.isfinite(cost[k, c])
        match = jnp.where(found, match.at[k].set(c.astype(jnp.int32)), match)
        cost = jnp.where(found, cost.at[k, :].set(jnp.inf).at[:, c].set(jnp.inf), cost)
        return cost, match, found

    # at most min(K, C) rounds; stops as soon as no pair is left within the gate
    init = (cost, jnp.full((K,), -1, jnp.int32), jnp.any(ok))
    _, match, _ = lax.while_loop(lambda c: c[2], body, init)
    return match


def init_tracks(K: int) -> Tracks:
    return Tracks(
        x=jnp.zeros((K, 4), jnp.float32),
        P=jnp.tile(jnp.eye(4, dtype=jnp.float32)[None], (K, 1, 1)),
        v_hat=jnp.zeros((K, 2), jnp.float32),
        alive=jnp.zeros((K,), bool),
        misses=jnp.zeros((K,), jnp.int32),
        hits=jnp.zeros((K,), jnp.int32),
        track_id=jnp.full((K,), -1, jnp.int32),
        static=jnp.zeros((K,), bool),
    )


def update_tracks(cfg: "PerceptionConfig", tracks: Tracks, next_id, centres, centre_valid, centre_static,
                  velocity_fn=None):
    """Predict, associate, update, smooth, delete and give birth (module docstring, step 8).

    Args:
      centres: ``(C, 2)`` cluster centres, world frame; ``centre_valid``, ``centre_static: (C,)``.
      velocity_fn: optional ``(match (K,), v_pred (K, 2)) -> (velocity (K, 2), ok (K,)[, cov
        (K, 2, 2)])``, a velocity measurement fused after the position update (step 8b); without
        ``cov`` its covariance is ``icp_velocity_noise^2 I``.

    Returns:
      ``(tracks, next_id, cluster_track (C,) int32 slot or -1, n_births, n_births_dropped)``.
    """
    K, C = tracks.alive.shape[0], centres.shape[0]
    F, Q, R = kalman_matrices(cfg.dt, cfg.process_noise, cfg.measurement_noise)
    xp, Pp = jax.vmap(kalman_predict, in_axes=(0, 0, None, None))(tracks.x, tracks.P, F, Q)
    match = associate(xp[:, :2], tracks.alive, centres, centre_valid, cfg.gate)
    matched = match >= 0
    z = centres[jnp.maximum(match, 0)]
    xu, Pu = jax.vmap(kalman_update, in_axes=(0, 0, 0, None))(xp, Pp, z, R)
    if velocity_fn is not None:
        res = velocity_fn(match, xp[:, 2:])
        zv, v_ok = res[0], res[1]
        if len(res) > 2:  # per-track measurement covariance
            Rv = res[2]
        else:
            Rv = jnp.broadcast_to(jnp.float32(cfg.icp_velocity_noise**2) * jnp.eye(2, dtype=jnp.float32),
                                  (zv.shape[0], 2, 2))
        xv, Pv = jax.vmap(kalman_update_velocity)(xu, Pu, zv, Rv)
        xu = jnp.where(v_ok[:, None], xv, xu)
        Pu = jnp.where(v_ok[:, None, None], Pv, Pu)
    x = jnp.where(matched[:, None], xu, xp)
    P = jnp.where(matched[:, None, None], Pu, Pp)
    a = cfg.alpha
    # v_hat_k = a v_hat_{k-1} + (1 - a) v_k, started at the first filtered velocity (the second
    # frame of a track) instead of at zero, so a new track is not biased slow for ~5 frames
    first = tracks.hits <= 1
    smoothed = jnp.where(first[:, None], x[:, 2:], a * tracks.v_hat + (1.0 - a) * x[:, 2:])
    v_hat = jnp.where(matched[:, None], smoothed, tracks.v_hat)
    misses = jnp.where(matched, 0, tracks.misses + 1)
    hits = jnp.where(matched, tracks.hits + 1, tracks.hits)
    static = jnp.where(matched, centre_static[jnp.maximum(match, 0)], tracks.static)
    alive = tracks.alive & (misses <= cfg.max_misses)

    # births: the r-th unmatched cluster takes the r-th free slot
    cl_taken = jnp.zeros((C,), bool).at[jnp.where(matched, match, C)].set(True, mode="drop")
    unmatched = centre_valid & ~cl_taken
    free = ~alive
    cl_rank = jnp.cumsum(unmatched.astype(jnp.int32)) - 1
    free_rank = jnp.cumsum(free.astype(jnp.int32)) - 1
    pair = free[:, None] & unmatched[None, :] & (free_rank[:, None] == cl_rank[None, :])  # (K, C)
    born = jnp.any(pair, axis=1)
    born_c = jnp.argmax(pair, axis=1).astype(jnp.int32)
    n_unmatched = jnp.sum(unmatched.astype(jnp.int32))
    n_births = jnp.sum(born.astype(jnp.int32))
    zc = centres[born_c]
    x0 = jnp.concatenate([zc, jnp.zeros_like(zc)], axis=1)
    P0 = jnp.diag(
        jnp.asarray(
            [cfg.measurement_noise**2] * 2 + [cfg.initial_velocity_std**2] * 2, jnp.float32
        )
    )
    x = jnp.where(born[:, None], x0, x)
    P = jnp.where(born[:, None, None], P0[None], P)
    v_hat = jnp.where(born[:, None], 0.0, v_hat)
    misses = jnp.where(born, 0, misses)
    hits = jnp.where(born, 1, hits)
    static = jnp.where(born, centre_static[born_c], static)
    track_id = jnp.where(born, next_id + free_rank, jnp.where(alive, tracks.track_id, -1))
    alive = alive | born
    slot_match = jnp.where(matched & alive, match, -1)
    cluster_track = jnp.full((C,), -1, jnp.int32)
    cluster_track = cluster_track.at[jnp.where(slot_match >= 0, slot_match, C)].set(
        jnp.arange(K, dtype=jnp.int32), mode="drop"
    )
    cluster_track = cluster_track.at[jnp.where(born, born_c, C)].set(
        jnp.arange(K, dtype=jnp.int32), mode="drop"
    )
    new = Tracks(x=x, P=P, v_hat=v_hat, alive=alive, misses=misses, hits=hits,
                 track_id=track_id.astype(jnp.int32), static=static)
    return new, next_id + n_births, cluster_track, n_births, n_unmatched - n_births


def reported_velocity(cfg: "PerceptionConfig", tracks: Tracks):
    v = tracks.v_hat
    speed = jnp.sqrt(jnp.sum(v * v, axis=-1))
    ok = tracks.alive & (tracks.hits >= cfg.min_hits) & ~tracks.static & (speed >= cfg.static_speed)
    scale = jnp.minimum(1.0, cfg.max_speed / jnp.maximum(speed, 1e-9))
    return jnp.where(ok[:, None], v * scale[:, None], 0.0)
