# planner/mfneupan for static scenes: the stall break (planner.py "Stall policy") and a 3 s
# history. In a static world a local planner can park for good where every move loses clearance
# (a narrow gap, a pocket between obstacles); the break makes the guard move it out. It backs
# away blind at up to max_reverse_speed, so it needs a memory of what is behind the robot longer
# than the 1 s of the default 10-frame history: with that history the break reversed into a
# forgotten baffle in the corridor world. Measured (ir-sim 2.12.0, success/collision/timeout;
# README "Static worlds: the stall break"):
#                               non_obs 0-29  corridor  convex/pf_obs  dyna_obs 0-99  dyna_non 0-199
#   mfneupan (default)          27/0/3        1/0/0     1/0/0 each     91/6/3         164/36/0
#   + stall_break_time 2        29/0/1        0/1/0     1/0/0 each     88/9/3         164/36/0
#   + perception.history_len 30 26/0/4        1/0/0
#   mfneupan_static (both)      30/0/0        1/0/0     1/0/0 each     93/3/4         164/36/0
# non_obs seeds 0-59: mfneupan 52/1/7, mfneupan_static 58/1/1 (p = 0.07; seed 36 lost, 7 gained).
# Among movers the calm test (no point faster than 0.3 m/s within 5 m) cannot see movers out of
# view; with the 1 s history the breaks there cost 3 dyna_obs episodes. Not the default: the
# issue asks for a 10-frame history, and among movers neither part has a measured gain.
defaults:
  - mfneupan
  - _self_
stall_break_time: 2.0
perception:
  history_len: 30
