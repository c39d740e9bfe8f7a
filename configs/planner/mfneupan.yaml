# MfNeuPAN: perception + prediction + the core planner (planner/neupan's settings), from raw
# points only. Keys mirror mfneupan_jax.planner.PlannerConfig; `multiframe` is
# mfneupan_jax.multiframe.MultiFrameConfig. Prediction is the top-level choice of run_irsim.yaml
# (python eval/run_irsim.py planner=mfneupan prediction=gmm); elsewhere
# prediction@planner.prediction=gmm. The measurements behind these settings: docs/ablations.md.
defaults:
  - neupan
  - /perception@perception: default
  - /prediction@prediction: ${oc.select:prediction,none}  # the top-level prediction choice (none without one)
  - _self_
seed: 0                   # seed of the prediction's PRNG key (virtual point sampling)
stall_d_max: 0.6          # m; a stall relaxes d_max only down to this (neupan: 0.3)
# The guard: a 1 s look-ahead against the moving points; its escapes may back away at up to
# 1 m/s from a mover near (NRMP itself stays at max_reverse_speed 0.3)
guard_horizon: 10         # look-ahead steps (0 = off)
guard_speeds: [-1.0, -0.6, 0.0, 0.5, 1.0, 2.0]  # m/s of the escape candidates
guard_turns: 7            # turn rates of the escape candidates, evenly spaced in [-w_clip, w_clip]
guard_calm_reverse: false  # true: with no fast point near, no escape reverses while turned off the route
# Static obstacles the robot no longer sees (the lidar covers the front half-plane, the history
# 1 s): no reversing while the heading is more than 60 degrees off the route's (outside the final
# approach; the robot turns instead of backing along the route), and after 2 s stalled with no
# fast point within 5 m a stall break (the guard's safest moving candidate for 1 s).
# Measurements: docs/static_worlds.md#one-default-for-static-and-dynamic-worlds.
reverse_heading_limit: 1.0471975511965976  # rad (60 deg); pi: reverse whenever NRMP wants
stall_break_time: 2.0     # s at the stall counter's cap before a break (0: off)
# Static points on the route ahead: the reference goes round them along a shortest path on a
# 64 x 64 grid of 0.35 m cells (22.4 m) centred on the robot (mfneupan_jax.reroute), instead of
# parking in front of a block NRMP alone cannot get round. Measurements:
# docs/paper_tables.md#case-4-the-grid-re-route.
reroute_cells: 64         # 0: off (the route itself)
# NRMP as the reference has it while moving: position-only obstacle rows (the heading term only
# once stalled, where it turns the robot out of a flat front) and no rate bound between the last
# action and the plan's first control. Both made the paths 7-13 % longer and cost successes among
# movers: docs/paper_tables.md#where-the-path-length-comes-from.
heading_sensitivity: false
heading_sensitivity_stalled: true
limit_first_accel: false
# Static points it has seen are kept (perception step 11) after they leave the 1 s history: the
# guard's escapes and the stall break back away and turn where the lidar does not look. They
# enter the multi-frame set only while no mover is near (multiframe.memory_calm_radius).
# Measurements: docs/static_worlds.md#the-static-point-memory-in-the-default.
perception:
  memory_len: 256         # static-point memory slots (0: off)
multiframe:               # mfneupan_jax.multiframe.MultiFrameConfig
  mode: union             # union (the paper's: every virtual point constrains every step) | time_indexed
  use_history: true       # past frames' points enter the multi-frame set
  max_sources: 32         # moving points (nearest) that get virtual points
  max_points: 100         # multi-frame set size; <= dune_max_num so the planner keeps all
  horizon: 10             # = receding
  weight_beta: 0.5        # w = 1 + beta |v| for moving points
  weight_decay: 1.0       # per-step factor of virtual point weights
  planner_velocities: true  # the planner moves current/history points by t dt v_hat
  max_input_points: 128   # raw points per frame (IR-SIM: 100 beams); beyond it the nearest in-band points are kept
  memory_calm_radius: 5.0  # m; the static memory's points enter the set only with no point faster than
  memory_calm_speed: 0.3   # m/s this within that radius (among movers it may hold where one stood still; 0 radius: always)
  memory_gate: robot       # robot: the radius around the robot (all memory in or out) | point: around each memory point
  memory_guard: false      # true: outside a calm scene the memory's points still reach the guard (not NRMP)
  coast_guard: false       # true: coasting movers' points (perception.coast_len > 0) reach the guard only (not NRMP)
  reroute_tentative: false  # true: the grid re-route also counts points of tracks not yet confirmed (reported at zero velocity) as static
