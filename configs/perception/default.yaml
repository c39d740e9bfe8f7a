# Multi-frame perception (mfneupan_jax.perception.PerceptionConfig), tuned for IR-SIM's
# 100-beam 180-degree lidar2d at 10 Hz. Keys are strict (a misspelling fails).
max_points: 128           # M: filtered points per frame (nearest the robot)
max_clusters: 32          # clusters that can get a track
max_tracks: 32            # track slots
history_len: 10           # past frames remembered (world frame)
dt: 0.1                   # must equal the planner's step_time
sensor_offset: [0.0, 0.0, 0.0]  # sensor origin (x, y, z) in the robot frame (m)
sensor_yaw: 0.0           # rad, in the robot frame
height_min: 0.05          # height band (robot frame, m), 3-D clouds only
height_max: 2.0
range_min: 0.0            # planar range band from the sensor (m)
range_max: 20.0
voxel_size: 0.1           # ground-plane voxel columns (m)
smooth_sigma: 0.05        # Gaussian neighbourhood smoothing (m; <= 0 disables)
smooth_radius: 0.15       # m
eps: 1.0                  # DBSCAN radius (m, the paper's)
min_pts: 3                # DBSCAN core threshold (the point itself included)
split_radius: 0.0         # track-guided split of clusters holding several tracks (step 6b, m); 0 = off
gate: 1.0                 # association gate (m)
max_misses: 3             # a track is deleted after more consecutive unmatched frames than this
min_hits: 3               # matched frames before a track's velocity is reported
process_noise: 1.0        # Kalman white-acceleration std (m/s^2); 3.0 measured worse in closed loop (docs/ablations.md)
measurement_noise: 0.2    # Kalman centre measurement std (m): centroids of partial views slide
initial_velocity_std: 2.0  # prior std of a new track's velocity (m/s)
alpha: 0.7                # exponential velocity smoothing (the paper's)
static_extent: 5.0        # clusters larger than this (bounding-box diagonal, m) are static
static_speed: 0.1         # smoothed speeds below this (m/s) are reported as zero
max_speed: 5.0            # reported speeds are clipped to this (m/s)
fov_half_angle: 1.5707963  # rad; 180-degree lidar (prunes the history of what the sensor sees)
fov_range: 10.0           # m
prune_history_in_fov: true  # drop history points the current scan can see
icp_iterations: 1         # registration velocity measurement (0 = centroid only); 1 fits the 1 ms budget
icp_trim: 0.3             # m; registration pairs farther apart are ignored
icp_min_points: 3         # fewest registered points for a velocity measurement
icp_velocity_noise: 0.3   # std of the registration velocity (m/s)
icp_prior: 1.0            # weight (in points) pulling the registration toward the predicted motion
memory_len: 0             # static-point memory slots (perception step 11); 0 = off
memory_time: 20.0         # s a memory point is kept after it was last seen
memory_cell: 0.15         # at most one memory point per grid cell (m)
memory_range: 10.0        # memory points farther from the robot are forgotten (m)
memory_max_speed: 0.1     # only confirmed tracks slower than this (m/s) enter it: the static ones
coast_len: 0              # slots of coasting movers (perception step 12): points reported at coast_min_speed
                          # or faster that left the view keep moving at their velocity; 0 = off
coast_time: 5.0           # s a coasting point is kept after it was last seen
coast_min_speed: 0.3      # m/s; slower points do not coast (0.1 coasted a corridor wall's sliding centroid)
