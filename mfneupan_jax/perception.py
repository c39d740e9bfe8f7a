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
11. *Static-point memory* (``memory_len > 0``; 0 here, 256 in ``planner=mfneupan``): the
    history forgets a point ``H`` frames after it was last seen. When it drops a point whose
    track was confirmed and slower than ``memory_max_speed`` when it was pushed (by default the
    points reported static, at zero velocity), the point moves, at the position where it was seen, into a memory of
    ``S`` world-frame slots, at most one per ``memory_cell`` grid cell (a free slot, else the
    oldest). A memory point is forgotten ``memory_time`` seconds after it was last seen, when it
    is farther than ``memory_range`` from the robot, or when it is in the field of view (pruned
    like the history). Faster and unconfirmed points never enter it: a mover that left the view
    is somewhere else by now. It keeps what is behind the robot for longer than the history can
    (a 3 s history costs three times the points), so that backing away is less blind.
12. *Coasting movers* (``coast_len > 0``; off by default): the points reported at
    ``coast_min_speed`` or faster that the history drops while out of view move into ``C``
    world-frame slots with their velocity (one per ``memory_cell`` cell, a free slot, else the
    oldest) and keep moving at it, every frame by ``dt`` times it, as the history's do: a mover
    that left the view is assumed to go on as it went. A coasting point is forgotten
    ``coast_time`` seconds after it was last seen, beyond ``memory_range``, or in the field of
    view (the scan covers it: a mover still there is seen again).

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

from mfneupan_jax.clustering import cluster_stats, dbscan, pairwise_sq, split_clusters
from mfneupan_jax.tracking import (
    Tracks,
    associate,
    icp_velocity,
    init_tracks,
    kalman_matrices,
    kalman_predict,
    kalman_update,
    kalman_update_velocity,
    reported_velocity,
    update_tracks,
)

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
      coast_len: ``C``, slots of the coasting movers (step 12; needs ``history_len >= 1``);
        0 = off.
      coast_time: a coasting point is forgotten this many seconds after it was last seen.
      coast_min_speed: only points reported at least this fast coast, m/s (slower ones: a wall
        whose partly seen centroid slides comes out at 0.1-0.3 m/s).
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
    coast_len: int = 0
    coast_time: float = 5.0
    coast_min_speed: float = 0.3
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
        if self.coast_len < 0:
            raise ValueError(f"PerceptionConfig.coast_len must be >= 0, got {self.coast_len}")
        if self.coast_len > 0:
            if self.history_len < 1:
                raise ValueError("PerceptionConfig.coast_len > 0 needs history_len >= 1: coasting "
                                 "takes the moving points the history ring drops")
            for name in ("coast_time", "coast_min_speed", "memory_cell", "memory_range"):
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
    coast_points: jax.Array  # (C, 2) world frame coasting movers (step 12)
    coast_velocities: jax.Array  # (C, 2)
    coast_mask: jax.Array  # (C,) bool
    coast_age: jax.Array  # (C,) int32 frames since the point was last seen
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
    point_tentative: jax.Array  # (M,) bool: its track is not confirmed yet (hits < min_hits): its zero velocity is no measurement
    history_points: jax.Array  # (H*M, 2) world frame, advanced to the current time
    history_velocities: jax.Array  # (H*M, 2)
    history_mask: jax.Array  # (H*M,) bool
    history_age: jax.Array  # (H*M,) int32 frames ago (1..H)
    memory_points: jax.Array  # (S, 2) world frame static-point memory (step 11)
    memory_mask: jax.Array  # (S,) bool
    memory_age: jax.Array  # (S,) int32 frames since last seen (> H, disjoint from the history)
    coast_points: jax.Array  # (C, 2) world frame coasting movers (step 12), advanced to now
    coast_velocities: jax.Array  # (C, 2)
    coast_mask: jax.Array  # (C,) bool
    coast_age: jax.Array  # (C,) int32 frames since last seen (> H)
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
    d2 = pairwise_sq(points)
    w = jnp.exp(-d2 / (2.0 * sigma * sigma)) * ((d2 <= radius * radius) & mask[None, :])
    w = jnp.where(mask[:, None], w, 0.0)
    den = jnp.sum(w, axis=1)
    sm = (w @ points) / jnp.maximum(den, 1e-12)[:, None]
    return jnp.where((mask & (den > 0))[:, None], sm, points)


def _in_view(cfg: PerceptionConfig, pose, points):
    """``points (..., 2)`` world frame inside the sensor's field of view at ``pose``."""
    th = pose[2] + cfg.sensor_yaw
    s_pos = pose[:2] + _rot(pose[2]) @ jnp.asarray(cfg.sensor_offset[:2], jnp.float32)
    rel = points - s_pos.reshape((1,) * (points.ndim - 1) + (2,))
    fwd = rel[..., 0] * jnp.cos(th) + rel[..., 1] * jnp.sin(th)
    dist = jnp.sqrt(jnp.sum(rel * rel, axis=-1))
    # |bearing| <= half angle  <=>  cos(bearing) >= cos(half angle)
    return (fwd >= math.cos(min(cfg.fov_half_angle, math.pi)) * dist) & (dist <= cfg.fov_range)


def _prune_memory(cfg: PerceptionConfig, pose, mem_p, mem_m, mem_a, keep_time: float):
    """Steps 11-12, first half: ages the slots one frame; drops expired (last seen more than
    ``keep_time`` seconds ago), distant and in-view points."""
    mem_a = mem_a + 1
    keep_frames = int(round(keep_time / cfg.dt))
    near = jnp.sum((mem_p - pose[None, :2]) ** 2, axis=-1) <= cfg.memory_range ** 2
    mem_m = mem_m & (mem_a <= keep_frames) & near
    if cfg.prune_history_in_fov:
        mem_m = mem_m & ~_in_view(cfg, pose, mem_p)
    return mem_m, mem_a


def _insert_memory(cfg: PerceptionConfig, pose, mem_p, mem_m, mem_a, cand, cand_m, extra=()):
    """Steps 11-12, second half: inserts the points the history ring drops.

    ``cand (M, 2)``, ``cand_m (M,)``: that frame (``H`` frames old), pruned like the history. A
    candidate is inserted unless a slot point or an earlier candidate lies in its ``memory_cell``
    grid cell; it takes a free slot, else the oldest one. ``extra``: ``(slot array, candidate
    array)`` pairs written alongside (the coasting velocities). Returns ``(mem_p, mem_m, mem_a,
    *extra slot arrays)``.
    """
    S, M = mem_p.shape[0], cand.shape[0]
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
    return (mem_p, mem_m, mem_a, *(a.at[dest].set(c, mode="drop") for a, c in extra))


# ----------------------------------------------------------------------------- main step


def init_state(cfg: PerceptionConfig) -> PerceptionState:
    """Empty tracks and history."""
    H, M = cfg.history_len, cfg.max_points
    return PerceptionState(
        tracks=init_tracks(cfg.max_tracks),
        next_id=jnp.int32(0),
        history_points=jnp.zeros((H, M, 2), jnp.float32),
        history_velocities=jnp.zeros((H, M, 2), jnp.float32),
        history_mask=jnp.zeros((H, M), bool),
        history_static=jnp.zeros((H if cfg.memory_len > 0 else 0, M), bool),
        memory_points=jnp.zeros((cfg.memory_len, 2), jnp.float32),
        memory_mask=jnp.zeros((cfg.memory_len,), bool),
        memory_age=jnp.zeros((cfg.memory_len,), jnp.int32),
        coast_points=jnp.zeros((cfg.coast_len, 2), jnp.float32),
        coast_velocities=jnp.zeros((cfg.coast_len, 2), jnp.float32),
        coast_mask=jnp.zeros((cfg.coast_len,), bool),
        coast_age=jnp.zeros((cfg.coast_len,), jnp.int32),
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
    v_track = reported_velocity(cfg, tracks)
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
    confirmed = has & (tracks.hits[jnp.maximum(slot, 0)] >= cfg.min_hits)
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
        slow_pt = msk & confirmed & (jnp.sum(vel * vel, axis=-1) < cfg.memory_max_speed ** 2)
        new_hs = jnp.concatenate([slow_pt[None], hs[:-1]], axis=0)
        mem_m, mem_a = _prune_memory(cfg, pose, mem_p, mem_m, mem_a, cfg.memory_time)
        seen_at = hp[-1] - (H * cfg.dt) * hv[-1]  # where it was seen, not where its velocity took it
        cand_m = hm[-1] & hs[-1]
        if cfg.prune_history_in_fov:
            cand_m = cand_m & ~_in_view(cfg, pose, seen_at)
        new_mem = _insert_memory(cfg, pose, mem_p, mem_m, mem_a, seen_at, cand_m)
    # coasting movers (step 12): advanced, aged and pruned for the output; the state also gets
    # the moving points of the frame the ring drops now (already advanced to now, out of view)
    co_p = state.coast_points + cfg.dt * state.coast_velocities
    co_v, co_m, co_a = state.coast_velocities, state.coast_mask, state.coast_age
    new_co = (co_p, co_m, co_a, co_v)
    if cfg.coast_len > 0:  # (then H >= 1)
        co_m, co_a = _prune_memory(cfg, pose, co_p, co_m, co_a, cfg.coast_time)
        moving = hm[-1] & (jnp.sum(hv[-1] * hv[-1], axis=-1) >= cfg.coast_min_speed ** 2)
        new_co = _insert_memory(cfg, pose, co_p, co_m, co_a, hp[-1], moving, ((co_v, hv[-1]),))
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
        coast_points=new_co[0],
        coast_velocities=new_co[3],
        coast_mask=new_co[1],
        coast_age=new_co[2],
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
        point_tentative=msk & has & ~confirmed,
        history_points=hp.reshape(H * M, 2),
        history_velocities=hv.reshape(H * M, 2),
        history_mask=hm.reshape(H * M),
        history_age=age.reshape(H * M),
        memory_points=mem_p,
        memory_mask=mem_m,
        memory_age=mem_a,
        coast_points=co_p,
        coast_velocities=co_v,
        coast_mask=co_m,
        coast_age=co_a,
        track_positions=tracks.x[:, :2],
        track_velocities=v_track,
        track_alive=tracks.alive,
        track_ids=tracks.track_id,
        counters=counters,
    )
    return new_state, out
