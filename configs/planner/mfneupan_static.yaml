# planner/mfneupan with a longer memory for static scenes: a 3 s history and the static-point
# memory (perception.py step 11), so that a stall break's blind backing-away knows more of what is
# behind the robot. The stall break and the reversing rule are planner/mfneupan's own.
# Measurements: docs/static_worlds.md.
defaults:
  - mfneupan
  - _self_
perception:
  history_len: 30         # frames (3 s)
  memory_len: 256         # static-point memory slots
