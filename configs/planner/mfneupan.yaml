# MfNeuPAN: perception + prediction + the core planner (planner/neupan's settings), from raw
# points only. Groups nested under the planner:
#   python eval/run_irsim.py planner=mfneupan prediction@planner.prediction=constant_velocity
#   python eval/run_irsim.py planner=mfneupan planner.multiframe.mode=time_indexed
defaults:
  - neupan
  - /perception@perception: default
  - /prediction@prediction: gmm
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
  planner_velocities: false
  max_input_points: 256
