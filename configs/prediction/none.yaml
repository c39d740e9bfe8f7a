# Ablation: no virtual points (current + history frames only).
defaults:
  - gmm
  - _self_
mode: none
