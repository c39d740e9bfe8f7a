"""Multi-frame obstacle perception from raw points: filtering, DBSCAN, tracking, history.

Notation
--------
Frames: the *sensor frame* is the lidar's (x forward, z up); it sits at ``sensor_offset``
(``(x, y, z)`` in the robot frame) with yaw ``sensor_yaw``. A robot pose is ``pose = [x, y, th]``
in the *world frame*. Internally points live in the *local frame*: world axes, origin at the robot
position (float32 stays exact far from the world origin); everything returned is in the world frame.

Shapes (all static, padded with boolean masks): raw input ``cloud: (N, 3)`` (3-D, sensor frame) or
``(N, 2)`` (a 2-D scan already converted to points, see :func:`scan_to_points`) with
``cloud_mask: (N,)``; ``M = max_points`` filtered points, ``C = max_clusters`` clusters,
``K = max_tracks`` tracks, ``H = history_len`` past frames, ``S = memory_len`` memory slots.

Pipeline of :func:`perceive` (one frame)
-----------------------------------------
1. *Validity*: a point is dropped when masked out or not finite (counted in ``n_nonfinite``).
2. *Height band* (3-D input only): keep ``height_min <= z_robot <= height_max`` with
   ``z_robot = sensor_offset_z + z``. *Range*: keep ``range_min <= ||p_xy|| <= range_max``.
3. *Voxel grid + projection*: the world-aligned grid of ``voxel_size`` columns (a voxel spans the
   whole height band, since the planner only sees the ground-plane projection); the first point (in
   input order) of each occupied column is kept, projected to 2-D. Exact, fixed-size: pairwise key
   comparison for ``N <= 1024``, a scatter-min into a dense ``(2R+1)^2`` column grid otherwise
   (``R = ceil(range_max / voxel_size) + 1``).
4. *Cap*: when more than ``M`` columns remain, the ``M`` nearest the robot are kept
   (``n_capped`` counts the rest).
5. *Gaussian smoothing* (``smooth_sigma > 0``): with ``d_ij = ||p_i - p_j||``,
   ``w_ij = exp(-d_ij^2 / (2 smooth_sigma^2)) [d_ij <= smooth_radius]`` over valid ``j`` (``i``
   included, so ``w_ii = 1``), ``p_i <- sum_j w_ij p_j / sum_j w_ij``.
6. *DBSCAN* (:func:`dbscan`), ``eps``, ``min_pts`` (the point itself counts, as in scikit-learn).
6b. *Track-guided split* (``split_radius > 0``, off by default; :func:`split_clusters`): with
   ``eps = 1 m`` two movers closer than 1 m form one DBSCAN cluster, whose single centre lies
   between them; one track then takes it and its velocity, the other starves. A confirmed track
   (``hits >= min_hits``) *claims* a cluster when at least ``min_pts`` of its points lie within
   ``split_radius`` of the track's predicted position ``p + dt v``. A cluster claimed by two or
   more tracks is split: each of its points goes to the nearest claiming track's predicted
   position (a Voronoi split), and each part is a cluster of its own. Clusters claimed once or not
   at all are left as DBSCAN made them; labels are renumbered in DBSCAN order.
7. *Clusters*: centre = mean of its points, extent = diagonal of its axis-aligned bounding box.
8. *Tracking* (:func:`update_tracks`): constant-velocity Kalman filter per track, state
   ``x = [px, py, vx, vy]``::

       F = [[I, dt I], [0, I]],  Q = sigma_a^2 [[dt^4/4 I, dt^3/2 I], [dt^3/2 I, dt^2 I]],
       H = [I, 0],               R = sigma_z^2 I
       predict: x <- F x,  P <- F P F^T + Q
       update:  S = H P H^T + R,  G = P H^T S^-1,  x <- x + G (z - H x),  P <- (I - G H) P

   Greedy global nearest-neighbour association of predicted track positions to cluster centres
   (repeatedly the closest pair within ``gate``), birth of a track for each unmatched cluster (in
   a free slot), deletion after more than ``max_misses`` consecutive misses. Exponential smoothing
   of the filtered velocity, ``v_hat_k = alpha v_hat_{k-1} + (1 - alpha) v_k``, initialized with
   the first filtered velocity (a track's second frame; zero at birth).
8b. *Registration velocity* (``icp_iterations > 0``): for a matched track, translation-only
   trimmed point-to-line ICP of its current points onto its points of the previous frame
   (nearest neighbour within ``icp_trim``; line normals ``n`` from each previous point's nearest
   same-track neighbour; ``t <- t + (sum n n^T + icp_prior I)^-1 sum n n^T r``, started from the
   predicted ``v dt``; point-to-line, since the beams hit different surface points every frame)
   gives ``z_v = t / dt``, fused as a second update with ``H_v = [0, I]`` and
   ``R_v = icp_velocity_noise^2 (n / 2) (sum n n^T + icp_prior I)^-1`` over the ``n`` registered
   points: ``icp_velocity_noise^2 I`` when the normals span the plane, large along the tangent of
   a single straight face (there the registration only repeats the prediction; an isotropic
   ``R_v`` pinned the filtered velocity to its own prediction along the face). Unlike the centroid, it does not slide when the visible part
   of an object changes with the viewpoint.
9. *Point velocities*: each point inherits its cluster's track ``v_hat`` when the track is
   confirmed (``hits >= min_hits``), the cluster is not *static* (extent ``<= static_extent``:
   walls and large structure, whose partially observed centroid slides with the viewpoint, come
   out at exactly zero) and ``||v_hat|| >= static_speed``; otherwise zero. Speeds are clipped to
   ``max_speed``. Noise points get zero velocity.
10. *History*: a ring of the last ``H`` frames of points in the world frame. Every frame each stored
    point is advanced by its velocity times ``dt`` (static points stay), then points inside the
    sensor's current field of view (``|bearing| <= fov_half_angle``, range ``<= fov_range``, from
    the sensor at the current pose) are dropped when ``prune_history_in_fov``: the current scan
    observes that region, so only obstacles that left the view are remembered.
11. *Static-point memory* (``memory_len > 0``, off by default): the history forgets a point
    ``H`` frames after it was last seen. When it drops a point whose track was confirmed and
    slower than ``memory_max_speed`` when it was pushed (by default the points reported static,
    at zero velocity), the point moves, at the position where it was seen, into a memory of
    ``S`` world-frame slots, at most one per ``memory_cell`` grid cell (a free slot, else the
    oldest). A memory point is forgotten ``memory_time`` seconds after it was last seen, when it
    is farther than ``memory_range`` from the robot, or when it is in the field of view (pruned
    like the history). Faster and unconfirmed points never enter it: a mover that left the view
    is somewhere else by now. It keeps what is behind the robot for longer than the history can
    (a 3 s history costs three times the points), so that backing away is less blind.

All state is an explicit pytree (:class:`PerceptionState`); :func:`perceive` is pure, jit-able
(``cfg`` static) and vmap-able over robots.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

__all__ = [
    "PerceptionConfig",
    "Tracks",
    "PerceptionState",
    "PerceptionCounters",
    "PerceptionOutput",
    "init_state",
    "perceive",
    "scan_to_points",
    "pad_points",
    "nearest_rows",
    "preprocess",
    "gaussian_smooth",
    "dbscan",
    "cluster_stats",
    "split_clusters",
    "kalman_matrices",
    "kalman_predict",
    "kalman_update",
    "kalman_update_velocity",
    "icp_velocity",
    "associate",
    "update_tracks",
]

_PAIRWISE_DEDUP_MAX = 1024


@dataclasses.dataclass(frozen=True)
class PerceptionConfig:
    """Static perception settings (hashable: a static argument of ``jax.jit``).

    Attributes:
      max_points: ``M``, filtered points kept per frame (nearest the robot).
      max_clusters: ``C``, clusters with a centre (farther ones, in DBSCAN order, get no track).
      max_tracks: ``K``, track slots.
      history_len: ``H``, past frames kept in the history ring.
      dt: frame period in seconds (Kalman step and history advance).
      sensor_offset: sensor origin ``(x, y, z)`` in the robot frame (m).
      sensor_yaw: sensor yaw in the robot frame (rad).
      height_min, height_max: height band in the robot frame (3-D input only), m.
      range_min, range_max: planar range band from the sensor, m.
      voxel_size: ground-plane voxel (column) size, m.
      smooth_sigma, smooth_radius: Gaussian smoothing (``smooth_sigma <= 0`` disables), m.
      eps, min_pts: DBSCAN neighbourhood radius (m) and core threshold (point itself included).
      gate: association gate between predicted track and cluster centre, m.
      max_misses: a track is deleted after more than this many consecutive unmatched frames.
      min_hits: matched frames before a track's velocity is reported.
      process_noise: ``sigma_a``, white-acceleration standard deviation, m/s^2.
      measurement_noise: ``sigma_z``, centre measurement standard deviation, m.
      initial_velocity_std: prior standard deviation of a new track's velocity, m/s.
      alpha: exponential velocity smoothing factor.
      static_extent: clusters whose bounding-box diagonal exceeds this are static, m.
      static_speed: smoothed speeds below this are reported as zero, m/s.
      max_speed: reported speeds are clipped to this, m/s.
      fov_half_angle, fov_range: sensor field of view used to prune the history.
      prune_history_in_fov: drop history points the current scan can see.
      icp_iterations: ``> 0`` adds a point-registration velocity measurement (step 8b; needs
        ``history_len >= 1``); 0 = centroid only.
      icp_trim: registration pairs farther apart than this are ignored, m.
      icp_min_points: fewest registered points for a velocity measurement.
      icp_velocity_noise: standard deviation of that measurement, m/s.
      icp_prior: weight (in points) pulling the registration toward the predicted motion,
        which fixes the unobservable direction along straight edges.
      memory_len: ``S``, slots of the static-point memory (step 11; needs ``history_len >= 1``);
        0 = off.
      memory_time: a memory point is forgotten this many seconds after it was last seen.
      memory_cell: grid cell (m) of the memory: at most one memory point per cell.
      memory_range: memory points farther than this from the robot are forgotten, m.
      memory_max_speed: only points of confirmed tracks slower than this enter the memory, m/s.
      split_radius: ``> 0`` splits a cluster that holds several confirmed tracks (step 6b): a
        track claims a cluster when ``min_pts`` of its points lie within this distance of the
        track's predicted position, m; 0 = off.
    """

    max_points: int = 128
    max_clusters: int = 32
    max_tracks: int = 32
    history_len: int = 10
    dt: float = 0.1
    sensor_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    sensor_yaw: float = 0.0
    height_min: float = 0.05
    height_max: float = 2.0
    range_min: float = 0.0
    range_max: float = 20.0
    voxel_size: float = 0.1
    smooth_sigma: float = 0.05
    smooth_radius: float = 0.15
    eps: float = 1.0
    min_pts: int = 3
    gate: float = 1.0
    max_misses: int = 3
    min_hits: int = 3
    process_noise: float = 1.0
    measurement_noise: float = 0.2
    initial_velocity_std: float = 2.0
    alpha: float = 0.7
    static_extent: float = 5.0
    static_speed: float = 0.1
    max_speed: float = 5.0
    fov_half_angle: float = math.pi / 2
    fov_range: float = 10.0
    prune_history_in_fov: bool = True
    icp_iterations: int = 1
    icp_trim: float = 0.3
    icp_min_points: int = 3
    icp_velocity_noise: float = 0.3
    icp_prior: float = 1.0
    memory_len: int = 0
    memory_time: float = 20.0
    memory_cell: float = 0.15
    memory_range: float = 10.0
    memory_max_speed: float = 0.1
    split_radius: float = 0.0

    def __post_init__(self):
        for name in ("max_points", "max_clusters", "max_tracks", "min_pts"):
            if getattr(self, name) < 1:
                raise ValueError(f"PerceptionConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.history_len < 0:
            raise ValueError(f"PerceptionConfig.history_len must be >= 0, got {self.history_len}")
        if self.memory_len < 0:
            raise ValueError(f"PerceptionConfig.memory_len must be >= 0, got {self.memory_len}")
        if self.memory_len > 0:
            if self.history_len < 1:
                raise ValueError("PerceptionConfig.memory_len > 0 needs history_len >= 1: the "
                                 "memory takes the static points the history ring drops")
            for name in ("memory_time", "memory_cell", "memory_range", "memory_max_speed"):
                if not getattr(self, name) > 0:
                    raise ValueError(f"PerceptionConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("dt", "voxel_size", "eps", "gate", "range_max", "measurement_noise"):
            if not getattr(self, name) > 0:
                raise ValueError(f"PerceptionConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.split_radius < 0:
            raise ValueError(f"PerceptionConfig.split_radius must be >= 0, got {self.split_radius}")
        if not 0.0 <= self.alpha < 1.0:
            raise ValueError(f"PerceptionConfig.alpha must be in [0, 1), got {self.alpha}")
        if self.height_max < self.height_min or self.range_max < self.range_min:
            raise ValueError("PerceptionConfig: empty height or range band")
        if len(self.sensor_offset) != 3:
            raise ValueError("PerceptionConfig.sensor_offset must have 3 entries (x, y, z)")
        if self.grid_cells > 16_000_000:
            raise ValueError(
                f"PerceptionConfig: range_max / voxel_size gives {self.grid_cells} grid columns; "
                "raise voxel_size or lower range_max"
            )

    @property
    def grid_radius(self) -> int:
        return int(math.ceil(self.range_max / self.voxel_size)) + 1

    @property
    def grid_cells(self) -> int:
        return (2 * self.grid_radius + 1) ** 2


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


class PerceptionState(NamedTuple):
    tracks: Tracks
    next_id: jax.Array  # () int32
    history_points: jax.Array  # (H, M, 2) world frame, index 0 = previous frame
    history_velocities: jax.Array  # (H, M, 2)
    history_mask: jax.Array  # (H, M) bool
    history_static: jax.Array  # (H, M) bool, a memory candidate when it leaves the ring (step 11); (0, M) without the memory
    memory_points: jax.Array  # (S, 2) world frame static-point memory
    memory_mask: jax.Array  # (S,) bool
    memory_age: jax.Array  # (S,) int32 frames since the point was last seen
    prev_track_id: jax.Array  # (M,) int32 track id of each point of the previous frame (-1 none)
    frame: jax.Array  # () int32 frames processed


class PerceptionCounters(NamedTuple):
    n_input: jax.Array  # points with a true input mask
    n_nonfinite: jax.Array  # masked-in points dropped for NaN / inf
    n_out_of_band: jax.Array  # finite points outside the height or range band
    n_voxels: jax.Array  # occupied voxel columns
    n_capped: jax.Array  # columns dropped by the max_points cap
    n_points: jax.Array  # points returned
    n_clusters: jax.Array  # DBSCAN clusters (all, including those beyond max_clusters)
    n_tracks: jax.Array  # alive tracks after this frame
    n_births: jax.Array
    n_births_dropped: jax.Array  # unmatched clusters that found no free track slot
    n_split_added: jax.Array  # clusters added by the track-guided split (step 6b; 0 when off)


class PerceptionOutput(NamedTuple):
    points: jax.Array  # (M, 2) world frame
    velocities: jax.Array  # (M, 2) estimated point velocities (zero for static / noise)
    mask: jax.Array  # (M,) bool
    source_index: jax.Array  # (M,) int32 row of the input cloud, -1 padding
    labels: jax.Array  # (M,) int32 cluster label (DBSCAN, then the step 6b split), -1 noise / padding
    point_track: jax.Array  # (M,) int32 track slot, -1 none
    point_track_id: jax.Array  # (M,) int32 track id, -1 none
    history_points: jax.Array  # (H*M, 2) world frame, advanced to the current time
    history_velocities: jax.Array  # (H*M, 2)
    history_mask: jax.Array  # (H*M,) bool
    history_age: jax.Array  # (H*M,) int32 frames ago (1..H)
    memory_points: jax.Array  # (S, 2) world frame static-point memory (step 11)
    memory_mask: jax.Array  # (S,) bool
    memory_age: jax.Array  # (S,) int32 frames since last seen (> H, disjoint from the history)
    track_positions: jax.Array  # (K, 2) filtered positions
    track_velocities: jax.Array  # (K, 2) smoothed velocities (as reported: static/unconfirmed -> 0)
    track_alive: jax.Array  # (K,) bool
    track_ids: jax.Array  # (K,) int32
    counters: PerceptionCounters


# ----------------------------------------------------------------------------- input helpers


def scan_to_points(ranges, angles, range_max: float, range_min: float = 0.0):
    """A 2-D lidar scan to sensor-frame points.

    Args:
      ranges: ``(N,)`` beam ranges; beams at or beyond ``range_max`` (no return), below
        ``range_min`` or not finite are masked out.
      angles: ``(N,)`` beam angles in the sensor frame (rad).

    Returns:
      ``points: (N, 2)`` and ``mask: (N,)`` (same array library as the inputs: numpy or jax).
    """
    xp = jnp if isinstance(ranges, jax.Array) or isinstance(angles, jax.Array) else np
    ranges = xp.asarray(ranges, dtype=xp.float32)
    angles = xp.asarray(angles, dtype=xp.float32)
    if ranges.ndim != 1 or ranges.shape != angles.shape:
        raise ValueError(f"scan_to_points: ranges {ranges.shape} and angles {angles.shape} must be equal 1-D")
    ok = xp.isfinite(ranges) & (ranges < range_max - 1e-3) & (ranges >= range_min)
    r = xp.where(ok, ranges, 0.0)
    pts = xp.stack([r * xp.cos(angles), r * xp.sin(angles)], axis=-1)
    return pts, ok


def nearest_rows(xy, max_n: int, eligible, origin=(0.0, 0.0)) -> np.ndarray:
    """Rows (ascending) of the points to keep when ``xy: (N, 2)`` holds more than ``max_n``.

    Eligible rows come first, nearest ``origin`` first; ineligible rows (masked out, non-finite,
    outside the sensor's bands: dropped later anyway) only fill what is left. Every eligible point
    dropped is at least as far from ``origin`` as every eligible point kept, so far clutter never
    pushes out a near obstacle. Input order is kept among the rows returned.
    """
    xy = np.asarray(xy, np.float64)
    n = xy.shape[0]
    if n <= max_n:
        return np.arange(n)
    d2 = np.sum((xy - np.asarray(origin, np.float64)[None, :]) ** 2, axis=1)
    key = np.where(np.asarray(eligible, bool) & np.isfinite(d2), d2, np.inf)
    # ineligible rows after every eligible one, in input order among themselves
    order = np.lexsort((np.arange(n), key))
    return np.sort(order[:max_n])


def pad_points(points, max_n: int, mask=None, *, origin=(0.0, 0.0), eligible=None,
               return_rows: bool = False):
    """User-facing boundary: validates a point array and pads it to a static size ``max_n``.

    Args:
      points: ``(N, 2)`` or ``(N, 3)`` array-like (``N`` may be 0).
      max_n: static padded size; beyond it the points nearest ``origin`` are kept
        (:func:`nearest_rows`), never a uniform stride (which drops near obstacles).
      mask: optional ``(N,)`` bool.
      origin: ``(x, y)`` the distances are measured from (the sensor: ``(0, 0)`` in the sensor
        frame; the robot position for world-frame points).
      eligible: optional ``(N,)`` bool, the rows the pipeline would keep (e.g. inside the height
        and range bands); default: masked-in finite rows.
      return_rows: also return the input rows kept (to subsample companion arrays alike).

    Returns:
      ``(padded (max_n, D) float32, mask (max_n,) bool, n_subsampled)`` where ``n_subsampled``
      counts input points dropped to fit ``max_n``; with ``return_rows`` a fourth element, the
      kept rows ``(k,)``.

    Raises:
      ValueError: wrong shape.
    """
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim == 1 and pts.size == 0:
        pts = pts.reshape(0, 2)
    if pts.ndim != 2 or pts.shape[1] not in (2, 3):
        raise ValueError(f"points must have shape (N, 2) or (N, 3), got {pts.shape}")
    m = np.ones(pts.shape[0], bool) if mask is None else np.asarray(mask, bool)
    if m.shape != (pts.shape[0],):
        raise ValueError(f"mask must have shape ({pts.shape[0]},), got {m.shape}")
    n_sub = 0
    rows = np.arange(pts.shape[0])
    if pts.shape[0] > max_n:
        ok = m & np.all(np.isfinite(pts), axis=1)
        if eligible is not None:
            ok &= np.asarray(eligible, bool)
        rows = nearest_rows(pts[:, :2], max_n, ok, origin)
        n_sub = pts.shape[0] - max_n
        pts, m = pts[rows], m[rows]
    out = np.zeros((max_n, pts.shape[1]), np.float32)
    out[: pts.shape[0]] = pts
    om = np.zeros(max_n, bool)
    om[: pts.shape[0]] = m
    if return_rows:
        return out, om, n_sub, rows
    return out, om, n_sub


# ----------------------------------------------------------------------------- geometry


def _rot(theta):
    c, s = jnp.cos(theta), jnp.sin(theta)
    return jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])


def _pairwise_sq(points):
    """``(N, N)`` squared distances, written per coordinate: a ``sum`` over the size-2 axis
    becomes a reduction fusion that is several times slower on CPU than the elementwise form."""
    dx = points[:, None, 0] - points[None, :, 0]
    dy = points[:, None, 1] - points[None, :, 1]
    return dx * dx + dy * dy


def preprocess(cfg: PerceptionConfig, cloud, cloud_mask, pose):
    """Steps 1-5: validity, bands, voxel columns, cap, smoothing.

    Returns:
      ``(points (M, 2) local frame, mask (M,), source_index (M,) int32 row of the input cloud
      (-1 padding), counts dict of int32 scalars)``.
    """
    n, dim = cloud.shape
    cloud = cloud.astype(jnp.float32)
    pose = pose.astype(jnp.float32)
    finite = jnp.all(jnp.isfinite(cloud), axis=-1)
    valid = cloud_mask & finite
    n_input = jnp.sum(cloud_mask.astype(jnp.int32))
    n_nonfinite = jnp.sum((cloud_mask & ~finite).astype(jnp.int32))
    safe = jnp.where(valid[:, None], cloud, 0.0)

    xy_s = safe[:, :2]
    rng = jnp.sqrt(jnp.sum(xy_s * xy_s, axis=-1))
    band = (rng >= cfg.range_min) & (rng <= cfg.range_max)
    if dim == 3:
        z = safe[:, 2] + cfg.sensor_offset[2]
        band = band & (z >= cfg.height_min) & (z <= cfg.height_max)
    keep = valid & band
    n_out_of_band = jnp.sum((valid & ~band).astype(jnp.int32))

    # sensor -> robot -> local (world axes, robot origin)
    rot_sensor = _rot(jnp.float32(cfg.sensor_yaw))
    xy_r = xy_s @ rot_sensor.T + jnp.asarray(cfg.sensor_offset[:2], jnp.float32)[None, :]
    local = xy_r @ _rot(pose[2]).T

    # voxel columns of a world-aligned grid, indexed relative to the robot's column
    v = cfg.voxel_size
    R = cfg.grid_radius
    world = local + pose[None, :2]
    cell = jnp.floor(world / v).astype(jnp.int32) - jnp.floor(pose[:2] / v).astype(jnp.int32)[None, :]
    cell = jnp.clip(cell, -R, R) + R
    key = cell[:, 0] * (2 * R + 1) + cell[:, 1]
    idx = jnp.arange(n, dtype=jnp.int32)
    if n <= _PAIRWISE_DEDUP_MAX:
        same = (key[:, None] == key[None, :]) & keep[None, :] & (idx[None, :] < idx[:, None])
        first = keep & ~jnp.any(same, axis=1)
    else:
        grid = jnp.full((cfg.grid_cells,), n, jnp.int32)
        grid = grid.at[jnp.where(keep, key, cfg.grid_cells)].min(idx, mode="drop")
        first = keep & (grid[key] == idx)
    n_voxels = jnp.sum(first.astype(jnp.int32))

    M = cfg.max_points
    d2 = jnp.sum(local * local, axis=-1)
    if n <= M:
        pts = jnp.concatenate([local, jnp.zeros((M - n, 2), jnp.float32)], axis=0)
        msk = jnp.concatenate([first, jnp.zeros((M - n,), bool)], axis=0)
        src = jnp.concatenate([idx, jnp.full((M - n,), -1, jnp.int32)], axis=0)
    else:
        score = jnp.where(first, -d2, -jnp.inf)
        top, sel = lax.top_k(score, M)
        pts = local[sel]
        msk = jnp.isfinite(top)
        src = sel.astype(jnp.int32)
    src = jnp.where(msk, src, -1)
    n_capped = jnp.maximum(n_voxels - M, 0)
    pts = jnp.where(msk[:, None], pts, 0.0)
    if cfg.smooth_sigma > 0:
        pts = gaussian_smooth(pts, msk, cfg.smooth_sigma, cfg.smooth_radius)
    counts = dict(
        n_input=n_input,
        n_nonfinite=n_nonfinite,
        n_out_of_band=n_out_of_band,
        n_voxels=n_voxels,
        n_capped=n_capped,
        n_points=jnp.sum(msk.astype(jnp.int32)),
    )
    return pts, msk, src, counts


def gaussian_smooth(points, mask, sigma: float, radius: float):
    """Gaussian-weighted neighbourhood smoothing (module docstring, step 5); masked rows unchanged."""
    d2 = _pairwise_sq(points)
    w = jnp.exp(-d2 / (2.0 * sigma * sigma)) * ((d2 <= radius * radius) & mask[None, :])
    w = jnp.where(mask[:, None], w, 0.0)
    den = jnp.sum(w, axis=1)
    sm = (w @ points) / jnp.maximum(den, 1e-12)[:, None]
    return jnp.where((mask & (den > 0))[:, None], sm, points)


# ----------------------------------------------------------------------------- clustering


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
    adj = (_pairwise_sq(points) <= eps * eps) & mask[:, None] & mask[None, :]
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


# ----------------------------------------------------------------------------- Kalman filter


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


def icp_velocity(cfg: PerceptionConfig, points, mask, labels, match, track_id, v_pred,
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


def _init_tracks(K: int) -> Tracks:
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


def update_tracks(cfg: PerceptionConfig, tracks: Tracks, next_id, centres, centre_valid, centre_static,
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


def _reported_velocity(cfg: PerceptionConfig, tracks: Tracks):
    v = tracks.v_hat
    speed = jnp.sqrt(jnp.sum(v * v, axis=-1))
    ok = tracks.alive & (tracks.hits >= cfg.min_hits) & ~tracks.static & (speed >= cfg.static_speed)
    scale = jnp.minimum(1.0, cfg.max_speed / jnp.maximum(speed, 1e-9))
    return jnp.where(ok[:, None], v * scale[:, None], 0.0)


def _in_view(cfg: PerceptionConfig, pose, points):
    """``points (..., 2)`` world frame inside the sensor's field of view at ``pose``."""
    th = pose[2] + cfg.sensor_yaw
    s_pos = pose[:2] + _rot(pose[2]) @ jnp.asarray(cfg.sensor_offset[:2], jnp.float32)
    rel = points - s_pos.reshape((1,) * (points.ndim - 1) + (2,))
    fwd = rel[..., 0] * jnp.cos(th) + rel[..., 1] * jnp.sin(th)
    dist = jnp.sqrt(jnp.sum(rel * rel, axis=-1))
    # |bearing| <= half angle  <=>  cos(bearing) >= cos(half angle)
    return (fwd >= math.cos(min(cfg.fov_half_angle, math.pi)) * dist) & (dist <= cfg.fov_range)


def _prune_memory(cfg: PerceptionConfig, pose, mem_p, mem_m, mem_a):
    """Step 11, first half: ages the memory one frame; drops expired, distant and in-view points."""
    mem_a = mem_a + 1
    keep_frames = int(round(cfg.memory_time / cfg.dt))
    near = jnp.sum((mem_p - pose[None, :2]) ** 2, axis=-1) <= cfg.memory_range ** 2
    mem_m = mem_m & (mem_a <= keep_frames) & near
    if cfg.prune_history_in_fov:
        mem_m = mem_m & ~_in_view(cfg, pose, mem_p)
    return mem_m, mem_a


def _insert_memory(cfg: PerceptionConfig, pose, mem_p, mem_m, mem_a, cand, cand_m):
    """Step 11, second half: inserts the static points the history ring drops.

    ``cand (M, 2)``, ``cand_m (M,)``: that frame (``H`` frames old) where it was seen, pruned like
    the history. A candidate is inserted unless a memory point or an earlier candidate lies in its
    ``memory_cell`` grid cell; it takes a free slot, else the oldest one.
    """
    S, M = cfg.memory_len, cand.shape[0]
    cand_m = cand_m & (jnp.sum((cand - pose[None, :2]) ** 2, axis=-1) <= cfg.memory_range ** 2)
    cell = jnp.floor(cand / cfg.memory_cell).astype(jnp.int32)
    mcell = jnp.floor(mem_p / cfg.memory_cell).astype(jnp.int32)
    same_mem = jnp.all(cell[:, None, :] == mcell[None, :, :], axis=-1) & mem_m[None, :]
    same_cand = jnp.all(cell[:, None, :] == cell[None, :, :], axis=-1) & cand_m[None, :]
    earlier = jnp.arange(M)[None, :] < jnp.arange(M)[:, None]
    new = cand_m & ~jnp.any(same_mem, axis=1) & ~jnp.any(same_cand & earlier, axis=1)
    rank = jnp.cumsum(new.astype(jnp.int32)) - 1
    # free slots first, then the oldest
    order = jnp.argsort(jnp.where(mem_m, -mem_a, jnp.iinfo(jnp.int32).min))
    dest = jnp.where(new & (rank < S), order[jnp.clip(rank, 0, S - 1)], S)
    mem_p = mem_p.at[dest].set(cand, mode="drop")
    mem_m = mem_m.at[dest].set(True, mode="drop")
    mem_a = mem_a.at[dest].set(cfg.history_len, mode="drop")
    return mem_p, mem_m, mem_a


# ----------------------------------------------------------------------------- main step


def init_state(cfg: PerceptionConfig) -> PerceptionState:
    """Empty tracks and history."""
    H, M = cfg.history_len, cfg.max_points
    return PerceptionState(
        tracks=_init_tracks(cfg.max_tracks),
        next_id=jnp.int32(0),
        history_points=jnp.zeros((H, M, 2), jnp.float32),
        history_velocities=jnp.zeros((H, M, 2), jnp.float32),
        history_mask=jnp.zeros((H, M), bool),
        history_static=jnp.zeros((H if cfg.memory_len > 0 else 0, M), bool),
        memory_points=jnp.zeros((cfg.memory_len, 2), jnp.float32),
        memory_mask=jnp.zeros((cfg.memory_len,), bool),
        memory_age=jnp.zeros((cfg.memory_len,), jnp.int32),
        prev_track_id=jnp.full((M,), -1, jnp.int32),
        frame=jnp.int32(0),
    )


def perceive(cfg: PerceptionConfig, state: PerceptionState, cloud, cloud_mask, pose,
             true_velocities=None):
    """One perception frame.

    Args:
      cfg: static configuration.
      state: previous :class:`PerceptionState` (:func:`init_state` for the first frame).
      cloud: ``(N, 3)`` sensor-frame 3-D points or ``(N, 2)`` 2-D scan points; any values where
        ``cloud_mask`` is false (NaN allowed).
      cloud_mask: ``(N,)`` bool.
      pose: ``(3,)`` robot pose ``[x, y, th]``, world frame.
      true_velocities: optional ``(N, 2)`` world-frame velocities of the input rows, for oracle
        ablations in simulation only: each kept point then carries the velocity of its input row
        (non-finite values become zero) instead of its track's estimate, and so does the history;
        clustering and tracking run unchanged.

    Returns:
      ``(new_state, PerceptionOutput)``.

    Raises:
      ValueError: at trace time, for shapes other than the above.
    """
    cloud = jnp.asarray(cloud)
    cloud_mask = jnp.asarray(cloud_mask)
    pose = jnp.asarray(pose)
    if cloud.ndim != 2 or cloud.shape[1] not in (2, 3):
        raise ValueError(f"perceive: cloud must have shape (N, 2) or (N, 3), got {cloud.shape}")
    if cloud_mask.shape != cloud.shape[:1] or cloud_mask.dtype != jnp.bool_:
        raise ValueError(f"perceive: cloud_mask must be bool of shape {cloud.shape[:1]}, got "
                         f"{cloud_mask.dtype}{cloud_mask.shape}")
    if pose.shape != (3,):
        raise ValueError(f"perceive: pose must have shape (3,), got {pose.shape}")
    if true_velocities is not None:
        true_velocities = jnp.asarray(true_velocities, jnp.float32)
        if true_velocities.shape != (cloud.shape[0], 2):
            raise ValueError(f"perceive: true_velocities must have shape ({cloud.shape[0]}, 2), "
                             f"got {true_velocities.shape}")
    pose = pose.astype(jnp.float32)
    pts, msk, src, counts = preprocess(cfg, cloud, cloud_mask, pose)
    labels, _ = dbscan(pts, msk, cfg.eps, cfg.min_pts)
    n_clusters = jnp.max(labels) + 1
    n_split_added = jnp.zeros((), jnp.int32)
    if cfg.split_radius > 0:
        tr = state.tracks
        pred = tr.x[:, :2] + cfg.dt * tr.x[:, 2:] - pose[None, :2]  # local frame
        labels, n_split_added = split_clusters(pts, msk, labels, pred, tr.alive & (tr.hits >= cfg.min_hits),
                                               cfg.split_radius, cfg.min_pts)
    centres, _, extent, cvalid = cluster_stats(pts, labels, cfg.max_clusters)
    world = pts + pose[None, :2]
    centres_w = centres + pose[None, :2]
    velocity_fn = None
    if cfg.icp_iterations > 0 and cfg.history_len > 0:
        def velocity_fn(match, v_pred):
            return icp_velocity(cfg, world, msk, labels, match, state.tracks.track_id, v_pred,
                                state.history_points[0], state.history_mask[0], state.prev_track_id)
    tracks, next_id, cluster_track, n_births, n_births_dropped = update_tracks(
        cfg, state.tracks, state.next_id, centres_w, cvalid, extent > cfg.static_extent, velocity_fn
    )
    v_track = _reported_velocity(cfg, tracks)
    C = cfg.max_clusters
    in_c = (labels >= 0) & (labels < C)
    slot = jnp.where(in_c, cluster_track[jnp.clip(labels, 0, C - 1)], -1)
    has = slot >= 0
    vel = jnp.where(has[:, None], v_track[jnp.maximum(slot, 0)], 0.0)
    if true_velocities is not None:  # oracle ablation (docstring)
        tv = true_velocities[jnp.maximum(src, 0)]
        vel = jnp.where(jnp.all(jnp.isfinite(tv), axis=1)[:, None], tv, 0.0)
    vel = jnp.where(msk[:, None], vel, 0.0)
    point_id = jnp.where(has, tracks.track_id[jnp.maximum(slot, 0)], -1)
    world = jnp.where(msk[:, None], world, 0.0)

    # history: advance stored frames, prune what the sensor sees now, then push this frame
    H, M = cfg.history_len, cfg.max_points
    hp = state.history_points + cfg.dt * state.history_velocities
    hm = state.history_mask
    if cfg.prune_history_in_fov and H > 0:
        hm = hm & ~_in_view(cfg, pose, hp)
    hv, hs = state.history_velocities, state.history_static
    # memory: the output holds what was in it (aged, pruned); the new state also gets the frame
    # the ring drops now, which this frame's history output still reports
    mem_p, mem_m, mem_a = state.memory_points, state.memory_mask, state.memory_age
    new_mem, new_hs = (mem_p, mem_m, mem_a), hs
    if cfg.memory_len > 0:  # (then H >= 1)
        confirmed = has & (tracks.hits[jnp.maximum(slot, 0)] >= cfg.min_hits)
        slow_pt = msk & confirmed & (jnp.sum(vel * vel, axis=-1) < cfg.memory_max_speed ** 2)
        new_hs = jnp.concatenate([slow_pt[None], hs[:-1]], axis=0)
        mem_m, mem_a = _prune_memory(cfg, pose, mem_p, mem_m, mem_a)
        seen_at = hp[-1] - (H * cfg.dt) * hv[-1]  # where it was seen, not where its velocity took it
        cand_m = hm[-1] & hs[-1]
        if cfg.prune_history_in_fov:
            cand_m = cand_m & ~_in_view(cfg, pose, seen_at)
        new_mem = _insert_memory(cfg, pose, mem_p, mem_m, mem_a, seen_at, cand_m)
    if H > 0:
        new_hp = jnp.concatenate([world[None], hp[:-1]], axis=0)
        new_hv = jnp.concatenate([vel[None], hv[:-1]], axis=0)
        new_hm = jnp.concatenate([msk[None], hm[:-1]], axis=0)
    else:
        new_hp, new_hv, new_hm = hp, hv, hm
    age = jnp.broadcast_to(jnp.arange(1, H + 1, dtype=jnp.int32)[:, None], (H, M))

    new_state = PerceptionState(
        tracks=tracks,
        next_id=next_id,
        history_points=new_hp,
        history_velocities=new_hv,
        history_mask=new_hm,
        history_static=new_hs,
        memory_points=new_mem[0],
        memory_mask=new_mem[1],
        memory_age=new_mem[2],
        prev_track_id=point_id.astype(jnp.int32),
        frame=state.frame + 1,
    )
    counters = PerceptionCounters(
        **counts,
        n_clusters=n_clusters.astype(jnp.int32),
        n_tracks=jnp.sum(tracks.alive.astype(jnp.int32)),
        n_births=n_births,
        n_births_dropped=n_births_dropped,
        n_split_added=n_split_added,
    )
    out = PerceptionOutput(
        points=world,
        velocities=vel,
        mask=msk,
        source_index=src,
        labels=labels,
        point_track=slot.astype(jnp.int32),
        point_track_id=point_id.astype(jnp.int32),
        history_points=hp.reshape(H * M, 2),
        history_velocities=hv.reshape(H * M, 2),
        history_mask=hm.reshape(H * M),
        history_age=age.reshape(H * M),
        memory_points=mem_p,
        memory_mask=mem_m,
        memory_age=mem_a,
        track_positions=tracks.x[:, :2],
        track_velocities=v_track,
        track_alive=tracks.alive,
        track_ids=tracks.track_id,
        counters=counters,
    )
    return new_state, out
