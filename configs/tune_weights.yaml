# Tune planner weights end to end on batched MJX rollouts (mfneupan_jax.tuning):
#   python train/tune_weights.py                                   # rho_1 and eta of planner=neupan
#   python train/tune_weights.py tune.names=[rho_1,eta,d_max] tune.iterations=40
#   python train/tune_weights.py planner=mfneupan                  # perception in the loop
# planner=neupan / neupan_gtvel: the single-frame planner on the lidar points; planner=mfneupan /
# mfneupan_gtvel: perception, prediction and the multi-frame set run in the loop.
defaults:
  - planner: neupan
  - robot: diff
  - _self_

scene:                     # mfneupan_jax.sim.mjx_env.MjxSceneConfig
  num_obstacles: 6
  obstacle_radius: 0.5
  lidar_beams: 100
  lidar_angle_range: 3.1415926
  lidar_range_max: 10.0
  lidar_height: 0.5
  dt: ${planner.step_time}
  steps: 120               # 12 s for a 20 m route
  route_length: 20.0
  speed_min: 0.3
  speed_max: 1.0
  static_fraction: 0.25
  robot_speed: ${planner.ref_speed}
  turn_rate: 0.0           # course changes per second of each mover (0: constant velocity)
  turn_angle: 1.5707963    # largest turn of one change (rad)
loss:                      # mfneupan_jax.sim.mjx_env.LossConfig
  progress_weight: 1.0
  collision_weight: 10.0
  control_weight: 0.0
  safe_distance: 0.2
  temperature: 0.05
tune:                      # mfneupan_jax.tuning.TuneConfig
  names: [rho_1, eta]
  iterations: 20
  learning_rate: 0.1
  sigma: 0.1
  pairs: 4
  batch: 8
  eval_batch: 32
  seed: 0
  max_grad_norm: 1.0
  gradient: smoothed       # smoothed (antithetic Gaussian smoothing) | pathwise (jax.grad, truncated)
  truncation: 10           # pathwise: steps between gradient cuts (0: none)
planner_velocities: null   # true: the planner (mfneupan: perception) gets each lidar point's true
                           # obstacle velocity; null: true for neupan*, *_gtvel, false for mfneupan
out_dir: ${hydra:runtime.output_dir}   # tune_weights.json / .csv / .png, tuned_weights.yaml
progress_bar: true
plot: true

wandb:
  mode: disabled   # disabled | offline | online
  project: mfneupan-jax
  name: null
