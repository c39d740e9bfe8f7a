# The single-frame planner (NeuPAN equivalent): keys mirror mfneupan_jax.planner.PlannerConfig,
# plus `weights` (PlannerWeights) and `checkpoint` (DUNE checkpoint directory; null = shipped).
# Defaults follow the reference's dynamic world for the diff robot.
receding: 10
step_time: 0.1
ref_speed: 4.0
max_speed: [8.0, 3.0]
max_reverse_speed: 0.3      # the lidar sees only the front: reversing stays slow (blind)
max_accel: [8.0, 3.0]
dune_max_num: 100
nrmp_max_num: 10
dune_candidate_factor: 0     # 0: DUNE on all dune_max_num points per step; c > 0: on the c*K nearest (same selection, faster)
max_input_points: 512
iter_num: 2
iter_threshold: 0.1
pan_early_exit: true       # false: fixed-length PAN loop (reverse-mode gradients; train/tune_weights.py)
arrive_threshold: 0.1
arrive_progress_margin: 1.0
path_interval: 0.1
path_max_points: 4096
path_window: 40
ref_decel: 2.0
approach_radius: 1.0
collision_threshold: 0.1
escape_speed: 0.5
v_filter: 0.0
w_clip: 3.0
# NRMP solver options (nrmp_iterations, nrmp_stages, nrmp_rho, ...) default to NRMPConfig's.
heading_sensitivity: true  # NRMP sees d(clearance)/d(heading) (needs nrmp lam_th support)
ref_speed_margin: 1.0      # v <= ref_speed + margin (planned and executed); null: max_speed only
# Stall policy: progress rate below stall_speed for stall_time -> restart PAN from rest (every
# stall_time while stalled) and relax d_max towards stall_d_max (q_s up by stall_q_gain) over
# stall_relax_time; undone as progress resumes.
stall_speed: 0.2
stall_time: 1.0
stall_relax_time: 2.0
stall_d_max: 0.3
stall_q_gain: 2.5
# Detour: lateral reference offsets (step, max) tried when the route ahead is blocked (the robot
# at a reference pose closer than detour_clearance to a point).
detour_max_offset: 3.0
detour_step: 0.25
detour_clearance: 0.3
los_lookahead: 2.0         # m; line-of-sight reference headings while stalled or detouring
# Guard (planner.py "Stop / escape policy"): the executed plan checked guard_horizon steps ahead
# against the points moved by their velocities; below guard_threshold it is replaced by the best
# constant control of {-max_reverse_speed} + guard_speeds x guard_turns turn rates. 0 = off
# (this single-frame planner; planner=mfneupan turns it on).
guard_horizon: 0
guard_threshold: 0.2
guard_speeds: [0.0, 0.5, 1.0, 2.0]
guard_turns: 5
guard_slack: 0.1
# Unseen margin (planner.py "Stop / escape policy"): with guard_unseen_speed > 0 (m/s, the speed
# bound of movers not yet seen) the guard prefers safe escapes that stay in space the sensor
# viewed during the last guard_unseen_frames steps. 0 = off. The view is the planner's
# guard_unseen_fov_half_angle / _fov_range / _sensor (defaults: a 180-degree, 10 m lidar at the
# robot's centre); planner=mfneupan takes them from its perception config.
guard_unseen_speed: 0.0
guard_unseen_frames: 20
guard_unseen_trigger: false
# Stall break (planner.py "Stall policy"): stalled at the counter's cap for stall_break_time s
# with no point faster than stall_break_static_speed within stall_break_radius, the guard
# executes its safest moving candidate for stall_break_steps steps. 0 = off (needs the guard).
stall_break_time: 0.0
stall_break_steps: 10
stall_break_radius: 5.0
stall_break_static_speed: 0.3
weights:
  q_s: 0.4
  p_u: 0.4
  eta: 15.0
  d_max: 1.0
  d_min: 0.1
  rho_1: 400.0
  bk: 0.1
checkpoint: null
