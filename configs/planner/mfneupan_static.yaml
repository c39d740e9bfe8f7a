# planner/mfneupan with a longer history for static scenes: 3 s of frames, so that a stall
# break's blind backing-away knows more of what is behind the robot. The static-point memory, the
# stall break and the reversing rule are planner/mfneupan's own. Measurements: docs/static_worlds.md.
defaults:
  - mfneupan
  - _self_
perception:
  history_len: 30         # frames (3 s)
