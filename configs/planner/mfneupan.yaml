# MfNeuPAN: perception + prediction + the core planner (planner/neupan's settings), from raw
# points only. Groups nested under the planner:
#   python eval/run_irsim.py planner=mfneupan prediction=gmm|gmm_real|constant_velocity|none
#   python eval/run_irsim.py planner=mfneupan prediction=gmm planner.multiframe.mode=time_indexed
# (run_irsim.yaml's top-level prediction choice; elsewhere prediction@planner.prediction=gmm)
# Defaults chosen from IR-SIM runs (ir-sim 2.12.0, seeds 0-9, reference routes, planner at
# a89126c..ab000b8, icp_iterations=1; success/collision/timeout; results/h/):
#   prediction=none + planner_velocities (default):   dyna_obs 9/1/0   dyna_non_obs 8/2/0
#   prediction=gmm, mode=union (the paper):            dyna_obs 9/1/0   dyna_non_obs 6/4/0
#   prediction=gmm, mode=time_indexed:                 dyna_obs 7/3/0   dyna_non_obs 7/3/0
#   prediction=constant_velocity, mode=time_indexed:   dyna_obs 7/3/0   dyna_non_obs 5/5/0
#   planner=neupan (single frame):                     dyna_obs 6/3/1   dyna_non_obs 3/7/0
# time_indexed: prediction sources get step index 0 (current pose only), virtual point j step j.
# Re-measured with the anisotropic registration covariance (perception.py), seeds 0-9
# (convex_obs/corridor/pf_obs: 1 episode), success/collision/timeout, two planner versions:
#   planner at deb6a8c:             dyna_obs  dyna_non_obs  non_obs  convex  corridor  pf_obs
#     before (isotropic R_v, stall_d_max 0.3; results/final): 9/1/0  8/2/0  8/0/2  0/1/0  1/0/0  1/0/0
#     process_noise 3.0, stall_d_max 0.6:                    10/0/0  9/1/0  7/0/3  1/0/0  1/0/0  1/0/0
#     process_noise 3.0, stall_d_max 0.3:                     9/1/0  8/2/0  6/0/4
#     process_noise 3.0, stall_d_max 0.6, isotropic R_v:     10/0/0  8/2/0
#   planner at c079ae5 (NRMP early exit, DUNE preselection):
#     before (isotropic R_v, process_noise 1.0, stall_d_max 0.3): 10/0/0  8/2/0  9/0/1  0/0/1  1/0/0  0/0/1
#     process_noise 1.0, stall_d_max 0.6 (default):            9/0/1  9/1/0  9/0/1  1/0/0  1/0/0  1/0/0
#     process_noise 3.0, stall_d_max 0.6:                      8/2/0  5/5/0  9/0/1  1/0/0  1/0/0  0/1/0
#     process_noise 1.0, stall_d_max 0.3:                             7/3/0
#   defaults (process_noise 1.0, stall_d_max 0.6), later planner versions (README tables):
#     1eb14e5 (dune_candidate_factor 2):  10/0/0  7/3/0  8/0/2  1/0/0  1/0/0  1/0/0
#     15da139 (dune_candidate_factor 0):   9/0/1  8/2/0  9/0/1  1/0/0  1/0/0  1/0/0
#     3696de9 (the guard below on):       10/0/0  8/2/0  8/0/2  1/0/0  1/0/0  1/0/0
# Outcomes flip seed by seed with small changes (chaotic RVO crowds; the planner version alone
# moves dyna_non_obs by 3 episodes): differences of one or two episodes are within noise.
# dyna_non_obs seed 5 collides with every setting tried (and with neupan / neupan_gtvel).
# The guard (planner.py "Stop / escape policy"), measured on 60 seeds (dyna_non_obs seeds 0-59,
# success/collision/timeout; planner after cb93014, results/s3 and /work/dbg/res in that session):
#   no guard (15da139 defaults):                                    45/15/0
#   guard, guard_speeds [0, 0.5, 1, 2] (reverse 0.3), 5 turns:      48/12/0
#   guard, guard_speeds [-1, -0.6, 0, 0.5, 1, 2], 5 turns:          50/10/0
#   guard, guard_speeds [-1, -0.6, 0, 0.5, 1, 2], 7 turns (default): 51/9/0
#     + guard_threshold 0.3:                                         47/13/0
#     + perception.history_len 20:                                   47/13/0  (5 turns: 53/7/0)
#     + stall_d_max 0.3:                                             52/8/0
#     + two-phase candidates (turn in place 2 or 4 steps, then drive): 48/12/0  (not kept)
#   neupan_gtvel (true velocities, single frame) + the guard:       48/12/0
# Later session (same planner; p = exact McNemar vs the default, eval/compare_runs.py):
#   no guard vs default: p = 0.11 (45/15 vs 51/9: not significant on 60 seeds)
#   guard_horizon 5 / 6 / 7:                                        52/8, 48/12, 53/7 (p 1.0, 0.45, 0.69)
#     (guard_horizon 5: seeds 0-9 10/0/0 but dyna_obs seeds 0-9 9/1/0; 0-29 29/1/0 vs 27/2/1)
#   guard_speeds + 4.0 (fast forward escapes):                      51/9/0
#   patch, not kept: reversing escapes scored 0.3 m lower:          49/11/0
#   patch, not kept: escapes ranked with movers' acceleration 2 / 4 m/s^2 taken off their
#     clearance (a tau^2 / 2):                                      42/18, 35/25 (p 0.02, <0.001)
#     (0.5 / 1 m/s^2 in the trigger as well as the ranking:         46/14, 48/12)
#   guard_threshold 0.15:                                           47/13/0
#   dyna_obs seeds 0-29 with stall_d_max 0.3 / 0.4:                25/4/1, 23/3/4
#   perception.process_noise 3.0 / measurement_noise 0.1 / icp_velocity_noise 0.15:
#                                                                   47/13, 53/7, 47/13 (velocity RMSE
#     0.61, 0.67, 0.63 m/s vs the default's 0.65: neither tracks the outcomes)
# dyna_obs seeds 0-29 with the default guard: 27/2/1 (planner=neupan: 26/3/1). Differences of
# 3-4 episodes in 60 are within noise; the guard's gain over no guard is the consistent part.
# 7 of the 9 collisions left are movers hitting the stalled robot from behind, where the lidar
# does not see.
# Information oracles (at ffe69a9, dyna_non_obs seeds 0-59; README "Where the remaining failures
# come from"; 360: run_irsim lidar.angle_range=6.2831852 lidar.number=200 with
# perception.fov_half_angle=3.1415926 multiframe.max_input_points=200 perception.max_points=256):
#   planner=mfneupan_gtvel (true point velocities):                 52/8/0  (p 1.0)
#     + perception.history_len 30:                                   54/6/0  (p 0.55)
#   360-degree lidar, estimated velocities:                          53/7/0  (p 0.73)
#   360-degree lidar + true velocities:                              58/2/0  (p 0.016)
#   ref_speed 5:                                                     54/6/0  (p 0.45; dyna_obs 0-29
#     24/5/1 vs 27/2/1, paths +6 % vs neupan: not kept)
#   dyna_obs seeds 0-29, planner=mfneupan_gtvel:                     23/6/1
# Occlusion-aware guard (planner.guard_unseen_*, README; seeds 0-9 in brackets):
#   guard_unseen_speed 1.41:                                         48/11/1 (10/0/0; p 0.51)
#     dyna_obs seeds 0-29: 27/3/0 (p 1.0 vs 27/2/1), paths -0.9 % vs the default; corridor
#     0/0/1 (timeout; default 1/0/0), non_obs 8/0/2, convex_obs and pf_obs 1/0/0
#   guard_unseen_speed 1.41, guard_unseen_trigger true:              51/8/1  (10/0/0; p 1.0)
#     dyna_obs seeds 0-29: 21/0/9 (p 0.031 vs 27/2/1), paths +17 %: not kept
# Final-approach fix (0ba814a, path.reference: a negative speed reference when the route end
# lies behind the robot). dyna_obs seeds 0-99: mfneupan 84/7/9 -> 91/6/3 (p 0.016, no episode
# lost), neupan 84/11/5 -> 86/12/2; dyna_non_obs: the default's 200 episodes unchanged.
#   guard_unseen_speed 1.41 at 0ba814a, dyna_obs seeds 0-9: 10/0/0, paths +0.2 % vs neupan
# 200 seeds (dyna_non_obs 0-199, README "On more seeds"; p vs the default):
#   default:                      164/36/0          planner=neupan:           126/74/0 (p < 0.001)
#   guard_horizon 0 (no guard):   149/51/0 (p 0.028) guard_horizon 7:         168/32/0 (p 0.60)
#   measurement_noise 0.1:        171/29/0 (p 0.35)  guard_unseen_speed 1.41: 158/40/2 (p 0.36)
#   paths vs neupan on the episodes both finish: +5.6 % (110 episodes, +3.2 % .. +8.1 %);
#   dyna_obs seeds 0-99 +2.0 % (78 episodes, +0.5 % .. +3.5 %)
#   where the path length comes from (dyna_non_obs 0-199; paths vs the default / vs neupan):
#     use_history false:        153/47/0 (p 0.16)  -4.0 % / +0.7 %
#     perception.history_len 5: 156/44/0 (p 0.27)  -1.4 % / +3.9 %
#     planner_velocities false: 159/41/0 (p 0.53)  -2.5 % / +2.6 %
# Patch not kept: the guard keeps its escape 2 / 3 / 5 / 10 more steps while it stays safe,
#   dyna_non_obs seeds 0-59: 50/10, 46/14, 51/9, 47/13 (default 51/9)
# Track-guided split (perception.split_radius 1.0, off; README "Merged movers"), on another
# machine than the rows above (AMD EPYC, AVX2), default at 716024a vs the split:
#   dyna_non_obs 0-199: 162/38/0 vs 173/27/0 (p 0.099); dyna_obs 0-49: 45/3/2 vs 42/7/1 (p 0.45)
#   seeds 0-9: dyna_non_obs 7/3/0 both; dyna_obs 10/0/0 vs 8/2/0
#   velocity RMSE 0.654 vs 0.599 m/s (dyna_non_obs), 0.310 vs 0.291 (dyna_obs)
defaults:
  - neupan
  - /perception@perception: default
  - /prediction@prediction: ${oc.select:prediction,none}  # the top-level prediction choice (none without one)
  - _self_
seed: 0                   # prediction key
# Stall relaxation of d_max only down to 0.6 m (neupan: 0.3): squeezing to 0.3 m among movers
# measured more collisions among movers (table above)
stall_d_max: 0.6
# The guard: a 1 s look-ahead against the moving points; its escapes may back away at up to
# 1 m/s (NRMP itself stays at max_reverse_speed 0.3)
guard_horizon: 10
guard_speeds: [-1.0, -0.6, 0.0, 0.5, 1.0, 2.0]
guard_turns: 7
multiframe:               # mfneupan_jax.multiframe.MultiFrameConfig
  mode: union             # union (the paper) | time_indexed
  use_history: true
  max_sources: 32         # moving points (nearest) that get virtual points
  max_points: 100         # multi-frame set size; <= dune_max_num so the planner keeps all
  horizon: 10             # = receding
  weight_beta: 0.5        # w = 1 + beta |v| for moving points
  weight_decay: 1.0
  planner_velocities: true  # the planner moves current/history points by t dt v_hat
  max_input_points: 128    # raw points per frame (IR-SIM: 100 beams); more are subsampled
