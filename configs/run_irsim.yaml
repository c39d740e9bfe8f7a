# Closed loop in IR-SIM (eval/run_irsim.py), one episode per seed:
#   python eval/run_irsim.py world=PATH_OR_NAME planner=neupan episodes=10 max_steps=1000 out=FILE.json
# Without arguments (the README's quick start): the multi-frame planner in the built-in dynamic
# world, 3 episodes.
defaults:
  - planner: mfneupan
  - robot: diff
  # planner=mfneupan's prediction mode (gmm | gmm_real | constant_velocity | none), also written
  # here at the top level; configs/planner/mfneupan.yaml loads this choice into planner.prediction
  # (listed after planner: Hydra resolves the defaults list from the end)
  - prediction: none
  - _self_

world: random_dynamic  # an IR-SIM YAML path, or a shipped world in configs/worlds/ (corridor, random_static, random_dynamic, small)
route: null            # YAML with ipath.waypoints / ipath.curve_style (reference_planner.yaml format); null: start -> the world's goal
episodes: 3
workers: 1             # processes running seeds side by side (same episodes as 1, seed for seed)
seed_start: 0          # seeds seed_start .. seed_start + episodes - 1
max_steps: 1000        # steps before an episode is a timeout
arrive_threshold: 0.1  # success radius around the route end (m), the reference's
out: null              # JSON path; default <hydra run dir>/irsim_<world>_<planner>.json (+ .csv)
save_gif: false        # off-screen rendering, one GIF per episode next to the JSON
record_trajectory: false  # poses, route and start obstacles per episode in the JSON
trace_radius: 0.0      # m; > 0: a per-step trace per episode in the JSON (pose, command, stall counter, guard
                       # and break flags, every obstacle within this radius: true centre, velocity, bearing)
plot: true             # PNG next to the JSON: robot paths and path length per seed, by outcome
controller: null       # registry name; null = the planner group choice (neupan, neupan_gtvel, ...)
progress_bar: true
log_level: ERROR       # IR-SIM's own logger
# IR-SIM 2.12.0 reports phantom lidar hits for polygons with a repeated vertex (its random_shape
# polygons); true: re-cast such returns exactly (counted per episode as phantom_returns).
repair_phantom_returns: true
# Sensing ablation: override the robot lidar2d of the world (a patched copy goes to
# <run dir>/worlds/<world>/env.yaml); null keeps the world's value. A 360-degree lidar:
#   lidar.angle_range=6.2831852 lidar.number=200 planner.perception.fov_half_angle=3.1415926
#   (with planner=mfneupan also planner.multiframe.max_input_points=200 planner.perception.max_points=256)
lidar:
  angle_range: null   # rad, centred on the heading
  number: null        # beams
  range_max: null     # m
# Tracking comparison on identical inputs (evaluation only, planner=mfneupan and its presets):
# name -> overrides of planner.perception for a perception that watches the driving planner's
# scans without steering. Each is scored like the planner's own (velocity RMSE, identity
# switches) in the JSON (episodes[].shadow_perception, summary.shadow_perception) and the table:
#   'shadow_perception={split: {split_radius: 1.0}, no_icp: {icp_iterations: 0}}'
shadow_perception: null
