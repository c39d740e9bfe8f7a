# DWA, the dynamic window approach (Fox, Burgard & Thrun 1997): the classical baseline.
# Keys mirror mfneupan_jax.dwa.DWAConfig (strict: a misspelled key is an error).
#   python eval/run_irsim.py world=... route=.../reference_planner.yaml planner=dwa
# How the defaults were chosen: docs/baselines.md.
step_time: 0.1
horizon: 20                 # rollout steps (predict time horizon * step_time = 2 s)
max_speed: [8.0, 3.0]       # [v, w] bounds
max_reverse_speed: 0.0      # v >= -max_reverse_speed (0: no reversing, the classical DWA)
max_accel: [8.0, 3.0]       # [a_v, a_w]: the window is last action +- max_accel * step_time
v_samples: 11               # grid of constant controls in the window (static)
w_samples: 21
weights:                    # objective J = sum of weight * normalized term (mfneupan_jax/dwa.py)
  goal: 1.0                 # progress towards the carrot over the rollout
  clearance: 0.5            # min(clearance, clearance_cap) / clearance_cap
  velocity: 0.3             # v / v_cap
  path: 0.1                 # 1 - min(route deviation of the rollout end, deviation_cap) / deviation_cap
clearance_cap: 1.0          # m; more clearance counts as this
safety_margin: 0.1          # m; rollouts closer than this to a point are inadmissible
deviation_cap: 2.0          # m; more route deviation counts as this
ref_speed: 4.0              # cap on v, like the other planners
lookahead: 16.0             # m along the route from the progress to the carrot (the goal)
arrive_threshold: 0.1       # m to the route end
arrive_progress_margin: 1.0 # m of arc length: arrival also needs the progress this near the end
rollout_model: euler        # euler (IR-SIM's discrete unicycle) | arc (continuous, closed form)
max_input_points: 512       # padded input size; beyond it the nearest points are kept
max_points: 128             # nearest points in the collision check
path_interval: 0.1          # m between route samples
path_max_points: 4096       # static route size
path_window: 40             # route samples searched ahead of the progress
