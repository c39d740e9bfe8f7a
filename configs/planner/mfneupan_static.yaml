# planner/mfneupan for static scenes: the stall break (planner.py "Stall policy"), a 3 s history
# and the static-point memory (perception.py step 11). In a static world a local planner can park
# for good where every move loses clearance (a narrow gap, a pocket between obstacles); the break
# makes the guard move it out. It backs away blind at up to max_reverse_speed, so it needs a
# memory of what is behind the robot longer than the 1 s of the default 10-frame history: with
# that history the break reversed into a forgotten baffle in the corridor world. The memory keeps
# static points the history has forgotten (20 s, one per 0.15 m cell). Measured (ir-sim 2.12.0,
# success/collision/timeout; README "Static worlds: the stall break and the static memory"):
#                                non_obs 0-59  corridor  random_static  dyna_obs 0-99  dyna_non 0-199
#   mfneupan (default)           52/1/7        1/0/0     8/1/1          91/6/3         164/36/0
#   + stall_break_time 2         -             0/1/0     -              88/9/3         164/36/0
#   + perception.memory_len 256  51/2/7        -         -              90/8/2         164/36/0
#   break + memory (10 frames)   56/0/4        1/0/0     -              87/11/2        -
#   break + history_len 30       58/1/1        1/0/0     9/1/0          93/3/4         164/36/0
#   mfneupan_static (all three)  59/0/1        1/0/0     9/0/1          93/3/4         164/36/0
# convex_obs, pf_obs: 1/0/0 each. Among movers the calm test (no point faster than 0.3 m/s within
# 5 m) cannot see movers out of view; with the 1 s history the breaks there cost 3 dyna_obs
# episodes (4 with the memory as well: it holds no movers). Not the default: the issue asks for a
# 10-frame history, and among movers none of the three parts has a measured gain.
defaults:
  - mfneupan
  - _self_
stall_break_time: 2.0
perception:
  history_len: 30
  memory_len: 256
