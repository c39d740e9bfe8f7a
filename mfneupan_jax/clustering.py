"""Clustering of the filtered ground-plane points: DBSCAN and cluster statistics.

Shapes are static, padded with boolean masks: ``points: (M, 2)``, ``mask: (M,)``, labels
``(M,)`` int32 (``-1`` noise or padding), ``C = max_clusters`` cluster slots. Used by
:func:`mfneupan_jax.perception.perceive` (steps 6, 6b and 7 of its pipeline).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

__all__ = ["pairwise_sq", "dbscan", "cluster_stats", "split_clusters"]


def pairwise_sq(points):
    """``(N, N)`` squared distances, written per coordinate: a ``sum`` over the size-2 axis
    becomes a reduction fusion that is several times slower on CPU than the elementwise form."""
    dx = points[:, None, 0] - points[None, :, 0]
    dy = points[:, None, 1] - points[None, :, 1]
    return dx * dx + dy * dy


def dbscan(points, mask, eps: float, min_pts: int):
    """DBSCAN over the valid rows of ``points: (M, 2)``; labels identical to scikit-learn's.

    A point is *core* when at least ``min_pts`` valid points (itself included) lie within
    ``eps`` (``<=``). Core components are found by min-label propagation over core-core edges
    with pointer jumping (``lax.while_loop``); each component is labelled by the rank of its
    smallest core index, as scikit-learn numbers clusters in order of their first core point. A
    border point (non-core, adjacent to a core) joins the adjacent cluster with the smallest
    label -- scikit-learn's rule, since it expands clusters one at a time in that order and a
    border point keeps the first label it gets.

    Returns:
      ``(labels (M,) int32 with -1 for noise and padding, core (M,) bool)``.
    """
    M = points.shape[0]
    adj = (pairwise_sq(points) <= eps * eps) & mask[:, None] & mask[None, :]
    deg = jnp.sum(adj.astype(jnp.int32), axis=1)
    core = mask & (deg >= min_pts)
    cc = adj & core[:, None] & core[None, :]
    idx = jnp.arange(M, dtype=jnp.int32)
    big = jnp.int32(M)
    lab0 = jnp.where(core, idx, big)

    def body(carry):
        lab, _ = carry
        nb = jnp.min(jnp.where(cc, lab[None, :], big), axis=1)
        new = jnp.minimum(lab, nb)
        new = jnp.where(core, new[jnp.minimum(new, M - 1)], big)
        return new, jnp.any(new != lab)

    lab, _ = lax.while_loop(lambda c: c[1], body, (lab0, jnp.array(True)))
    border = jnp.min(jnp.where(adj & core[None, :], lab[None, :], big), axis=1)
    lab = jnp.where(core, lab, border)
    assigned = mask & (lab < big)
    root = core & (lab == idx)
    rank = jnp.cumsum(root.astype(jnp.int32)) - 1
    labels = jnp.where(assigned, rank[jnp.minimum(lab, M - 1)], -1)
    return labels.astype(jnp.int32), core


def cluster_stats(points, labels, max_clusters: int):
    """Centre ``(C, 2)``, point count ``(C,)``, bounding-box diagonal ``(C,)`` and validity ``(C,)``.

    Labels ``>= C`` (and ``-1``) are ignored. Dense one-hot reductions (faster than scatters here).
    """
    C = max_clusters
    oh = labels[:, None] == jnp.arange(C, dtype=labels.dtype)[None, :]  # (M, C)
    cnt = jnp.sum(oh.astype(jnp.float32), axis=0)
    s = oh.astype(points.dtype).T @ points
    big = jnp.float32(1e9)
    lo = jnp.min(jnp.where(oh[..., None], points[:, None, :], big), axis=0)
    hi = jnp.max(jnp.where(oh[..., None], points[:, None, :], -big), axis=0)
    valid = cnt > 0
    centre = jnp.where(valid[:, None], s / jnp.maximum(cnt, 1.0)[:, None], 0.0)
    ext = jnp.where(valid[:, None], hi - lo, 0.0)
    extent = jnp.sqrt(jnp.sum(ext * ext, axis=-1))
    return centre, cnt, extent, valid


def split_clusters(points, mask, labels, track_pos, track_ok, radius: float, min_pts: int):
    """Track-guided split of DBSCAN clusters that hold several tracks (module docstring, step 6b).

    Args:
      points: ``(M, 2)``; mask ``(M,)``; labels ``(M,)`` DBSCAN labels (-1 noise / padding).
      track_pos: ``(K, 2)`` predicted track positions (same frame as ``points``).
      track_ok: ``(K,)`` bool, tracks that may claim a cluster.
      radius: claim radius, m; min_pts: points within ``radius`` a claim needs.

    Returns:
      ``(labels (M,) int32, n_added () int32)``: the new labels, consecutive from 0 in the order
      of the DBSCAN labels (a split cluster's parts in track-slot order), and how many clusters
      the splits added.
    """
    M, K = labels.shape[0], track_pos.shape[0]
    valid = mask & (labels >= 0)
    lab = jnp.where(valid, labels, M)  # row M: no cluster
    d2 = jnp.sum((points[:, None, :] - track_pos[None, :, :]) ** 2, axis=-1)  # (M, K)
    near = (d2 <= radius * radius) & track_ok[None, :] & valid[:, None]
    # claims (cluster, track): points of the cluster within the radius of the track
    n_near = jax.ops.segment_sum(near.astype(jnp.int32), lab, num_segments=M + 1)  # (M + 1, K)
    claim_c = n_near >= min_pts
    split_c = jnp.sum(claim_c.astype(jnp.int32), axis=1) >= 2
    claim = claim_c[lab]
    part = jnp.argmin(jnp.where(claim, d2, jnp.inf), axis=1)
    sub = jnp.where(split_c[lab], part + 1, 0)  # 0: the whole cluster
    # renumber the occupied (cluster, part) cells in row-major order: DBSCAN order, then slot
    present = jnp.zeros((M + 1, K + 1), bool).at[lab, sub].set(True).at[M].set(False)
    rank = (jnp.cumsum(present.reshape(-1).astype(jnp.int32)) - 1).reshape(M + 1, K + 1)
    new = jnp.where(valid, rank[lab, sub], -1).astype(jnp.int32)
    n_added = jnp.sum(present.astype(jnp.int32)) - jnp.sum(jnp.any(present, axis=1).astype(jnp.int32))
    return new, n_added
