# Oracle ablation (simulation only): planner/mfneupan with the simulator's true point velocities
# (lidar has_velocity) in place of the estimated ones; clustering, tracking, history, the guard
# and the planner are unchanged. It measures how much of mfneupan's remaining failure comes from
# velocity estimation error (docs/ablations.md, "information oracles").
defaults:
  - mfneupan
  - _self_
