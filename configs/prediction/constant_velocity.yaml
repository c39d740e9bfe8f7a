# Ablation: p_j = p + j dt v, no scatter.
defaults:
  - gmm
  - _self_
mode: constant_velocity
