# MfNeuPAN: perception + prediction + the core planner (planner/neupan's settings), from raw
# points only. Groups nested under the planner:
#   python eval/run_irsim.py planner=mfneupan prediction=gmm|gmm_real|constant_velocity|none
#   python eval/run_irsim.py planner=mfneupan prediction=gmm planner.multiframe.mode=time_indexed
# (run_irsim.yaml's top-level prediction choice; elsewhere prediction@planner.prediction=gmm)
# Defaults chosen from IR-SIM runs (seeds 0-9, reference routes, successes / collisions):
#   estimated velocities into the planner (planner_velocities), no virtual points:
#     dyna_obs 9/1, dyna_non_obs 9/1
#   GMM union virtual points, no planner velocities: dyna_obs 9/1, dyna_non_obs 7/3
#   GMM time_indexed, no planner velocities:                        dyna_non_obs 7/3
#   GMM union + planner velocities: dyna_non_obs 5/5; GMM time_indexed + planner velocities: 6/3
defaults:
  - neupan
  - /perception@perception: default
  - /prediction@prediction: ${oc.select:prediction,none}  # the top-level prediction choice (none without one)
  - _self_
seed: 0                   # prediction key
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
