# The reference NeuPAN's behaviour, as a faithful single-frame baseline: the same NRMP problem
# (position-only obstacle rows), the full speed box (reversing as fast as driving forward, at
# up to max_speed), no speed cap above ref_speed, no stall policy or detour, and the reference's
# stop rule (exactly [0, 0] while the clearance is below collision_threshold). With a route file
# (`route=.../reference_planner.yaml`), from_route takes that file's weights and MPC settings,
# as the reference does; planner=neupan keeps this project's improvements.
defaults:
  - neupan
  - _self_
max_reverse_speed: 8.0
ref_speed_margin: null
heading_sensitivity: false
stall_policy: false
detour_max_offset: 0.0
stop_policy: stop
from_route: true
weights:
  q_s: 0.5
  p_u: 1.0
  eta: 15.0
  d_max: 1.0
  d_min: 0.1
  rho_1: 400.0
  bk: 0.1
