# planner/mfneupan for static scenes: the stall break (docstring "Stall policy"), a 3 s history,
# the static-point memory (perception.py step 11), and no reversing while the heading is more
# than 60 degrees off the route's. A stalled robot in a calm scene is moved out by the guard's
# safest moving candidate, which backs away blind, so it needs a memory of what is behind the
# robot longer than the default 1 s. Measurements: docs/static_worlds.md.
defaults:
  - mfneupan
  - _self_
stall_break_time: 2.0     # s at the stall counter's cap before a break
reverse_heading_limit: 1.0471975511965976  # rad (60 deg): turned further from the route, turn, do not back along it
perception:
  history_len: 30         # frames (3 s)
  memory_len: 256         # static-point memory slots
