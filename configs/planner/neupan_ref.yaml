# The reference NeuPAN's behaviour, as a faithful single-frame baseline: the same NRMP problem
# (position-only obstacle rows, no rate bound between the last action and the plan's first
# control), the full speed box (reversing as fast as driving forward), no
# speed cap above ref_speed, no stall policy or detour, and the reference's stop rule. With a
# route file (route=.../reference_planner.yaml) that file's weights and MPC settings are used;
# command-line overrides win. planner=neupan keeps this project's improvements.
defaults:
  - neupan
  - _self_
max_reverse_speed: 8.0      # = max_speed[0]: the full speed box
limit_first_accel: false    # only consecutive plan controls are rate-limited: the command may jump within the box
ref_speed_margin: null      # no cap above ref_speed (max_speed only)
heading_sensitivity: false  # position-only obstacle rows
stall_policy: false         # no restarts, margin relaxation, detour or line-of-sight headings
detour_max_offset: 0.0      # no detour
stop_policy: stop           # exactly [0, 0] while the clearance is below collision_threshold
from_route: true            # take weights and MPC settings from the route file, when one is given
weights:                    # without a route file; a route file's adjust section replaces those it sets
  q_s: 0.5
  p_u: 1.0
  eta: 15.0
  d_max: 1.0
  d_min: 0.1
  rho_1: 400.0
  bk: 0.1
