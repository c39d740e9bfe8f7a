# The single-frame planner fed with the simulator's true point velocities (lidar has_velocity),
# like the reference's `-v` mode. Same planner settings as planner/neupan.
defaults:
  - neupan
  - _self_
