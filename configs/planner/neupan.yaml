# The single-frame planner (NeuPAN with this project's improvements): keys mirror
# mfneupan_jax.planner.PlannerConfig, plus `weights` (PlannerWeights) and `checkpoint`.
# Defaults follow the reference's dynamic world for the diff robot.
receding: 10                # T, MPC horizon steps
step_time: 0.1              # s per control step
ref_speed: 4.0              # m/s along the route
max_speed: [8.0, 3.0]       # [v m/s, w rad/s] upper bounds
max_reverse_speed: 0.3      # m/s; the lidar sees only the front: reversing stays slow (blind)
reverse_heading_limit: 3.141592653589793  # rad; NRMP reverses only with the heading this close to the route's (pi: always)
max_accel: [8.0, 3.0]       # [m/s^2, rad/s^2]
limit_first_accel: true     # the plan's first control rate-limited against the last action too
dune_max_num: 100           # points kept for DUNE (the nearest valid ones)
nrmp_max_num: 10            # K, points per horizon step in NRMP
dune_candidate_factor: 0    # 0: DUNE on all dune_max_num points per step; c > 0: on the c*K nearest (same selection, faster)
max_input_points: 512       # padded input size of Planner.step; beyond it the nearest points are kept
iter_num: 2                 # PAN iterations (DUNE <-> NRMP) per step
iter_threshold: 0.1         # PAN stops early when the plan moves less than this
pan_early_exit: true        # false: fixed-length PAN loop (reverse-mode gradients; train/tune_weights.py)
arrive_threshold: 0.1       # m from the route end that counts as arrived
arrive_progress_margin: 1.0  # m; arrival also needs the progress within this arc length of the end
path_interval: 0.1          # m between route samples
path_max_points: 4096       # route samples (a longer route is an error)
path_window: 40             # samples searched ahead of the progress for the nearest path point
ref_decel: 2.0              # m/s^2 of the reference speed's ramp at the route end
approach_radius: 1.0        # m of remaining route below which reference headings point at the end
collision_threshold: 0.1    # m of clearance below which the escape policy runs
escape_speed: 0.5           # m/s cap while in danger
v_filter: 0.0               # low-pass coefficient on v in [0, 1); 0 = off
w_clip: 3.0                 # rad/s clip of the output turn rate
# NRMP solver options (nrmp_iterations, nrmp_stages, nrmp_rho, ...) default to NRMPConfig's.
heading_sensitivity: true   # NRMP sees d(clearance)/d(heading), so a flat front can turn away
heading_sensitivity_stalled: false  # with heading_sensitivity false: the heading term only while stalled
ref_speed_margin: 1.0       # v <= ref_speed + margin (planned and executed); null: max_speed only
# Stall policy: progress rate below stall_speed for stall_time -> restart PAN from rest (every
# stall_time while stalled) and relax d_max towards stall_d_max (q_s up by stall_q_gain) over
# stall_relax_time; undone as progress resumes.
stall_speed: 0.2            # m/s
stall_time: 1.0             # s
stall_relax_time: 2.0       # s
stall_d_max: 0.3            # m
stall_q_gain: 2.5
# Detour: lateral reference offsets (step, max) tried when the route ahead is blocked (the robot
# at a reference pose closer than detour_clearance to a point). 0 max offset = off.
detour_max_offset: 3.0      # m
detour_step: 0.25           # m
detour_clearance: 0.3       # m
los_lookahead: 2.0          # m; line-of-sight reference headings while stalled or detouring
# Grid re-route (mfneupan_jax.reroute): with static points on the route within reroute_lookahead
# m ahead, the reference follows a shortest path round them on a reroute_cells x reroute_cells
# grid of reroute_cell m centred on the robot. 0 cells = off.
reroute_cells: 0
reroute_cell: 0.35          # m
reroute_lookahead: 10.0     # m
reroute_clearance: 0.3      # m beyond half the robot's larger side: cells nearer a point are blocked
reroute_margin: 1.0         # m over which a cell's cost falls from 1 + reroute_margin_cost to 1
reroute_margin_cost: 4.0
reroute_speed: 0.3          # m/s; slower points count as static
reroute_keep: 0.5           # cost factor of the cells along the last re-route (keeps its side)
# Guard (docstring "Stop / escape policy"): the executed plan checked guard_horizon steps ahead
# against the points moved by their velocities; below guard_threshold it is replaced by the best
# constant control of {-max_reverse_speed} + guard_speeds x guard_turns turn rates. 0 = off
# (this single-frame planner; planner=mfneupan turns it on).
guard_horizon: 0            # steps
guard_threshold: 0.2        # m
guard_speeds: [0.0, 0.5, 1.0, 2.0]  # m/s
guard_turns: 5
guard_slack: 0.1            # m/s of clearance allowance per second of look-ahead
# Unseen margin (docstring "Stop / escape policy"): with guard_unseen_speed > 0 (m/s, the speed
# bound of movers not yet seen) the guard prefers safe escapes that stay in space the sensor
# viewed during the last guard_unseen_frames steps. 0 = off. The view is the planner's
# guard_unseen_fov_half_angle / _fov_range / _sensor (defaults: a 180-degree, 10 m lidar at the
# robot's centre); planner=mfneupan takes them from its perception config.
guard_unseen_speed: 0.0     # m/s
guard_unseen_frames: 20     # past sensor poses remembered
guard_unseen_trigger: false  # true: a plan reversing into unseen space also triggers the guard
# true: with no point faster than stall_break_static_speed within stall_break_radius (calm), the
# guard's candidates follow reverse_heading_limit too (none reverses while turned off the route)
guard_calm_reverse: false
guard_calm_reverse_speed: null  # m/s; in a calm scene the guard's candidates reverse no faster (null: no cap)
# Stall break (docstring "Stall policy"): stalled at the counter's cap for stall_break_time s
# with no point faster than stall_break_static_speed within stall_break_radius, the guard
# executes its safest moving candidate for stall_break_steps steps. 0 = off (needs the guard).
stall_break_time: 0.0       # s
stall_break_steps: 10
stall_break_rank: clearance  # clearance: the largest look-ahead score | reference: the end nearest the reference
stall_break_clearance: null  # m; the look-ahead score a break's candidate keeps (null: guard_threshold)
stall_break_radius: 5.0     # m
stall_break_static_speed: 0.3  # m/s
weights:                    # NRMP's differentiable weights (mfneupan_jax.nrmp.NRMPWeights)
  q_s: 0.4                  # state tracking
  p_u: 0.4                  # speed tracking
  eta: 15.0                 # reward on the distance variable d
  d_max: 1.0                # m, upper bound of d
  d_min: 0.1                # m, lower bound of d
  rho_1: 400.0              # obstacle penalty
  bk: 0.1                   # proximal term to the last plan
checkpoint: null            # DUNE checkpoint directory; null = the shipped one
