# Tune planner weights end to end on batched MJX rollouts (mfneupan_jax.tuning; docs/tuning.md):
#   python train/tune_weights.py                                   # rho_1 and eta of planner=neupan
#   python train/tune_weights.py tune.names=[rho_1,eta,d_max] tune.iterations=40
#   python train/tune_weights.py planner=mfneupan                  # perception in the loop
#   W=../shared/anchors/irsim_worlds/dyna_non_obs                  # an IR-SIM world's scenes:
#   python train/tune_weights.py world=$W/env.yaml route=$W/reference_planner.yaml planner=mfneupan
# planner=neupan / neupan_gtvel: the single-frame planner on the lidar points; planner=mfneupan /
# mfneupan_gtvel: perception, prediction and the multi-frame set run in the loop.
defaults:
  - planner: neupan
  - robot: diff
  - _self_

world: null                # an IR-SIM world YAML or a shipped world (configs/worlds): tune on its
                           # scenes in the batch engine; null: the straight-route scenes of scene:
route: null                # with world=: its reference_planner.yaml (route, neupan_ref's settings)
world_steps: 150           # with world=: control steps of a training rollout (cut there)
eval_max_steps: 1000       # with world=: held-out episodes run to the end, at most this long
eval_seed_start: 0         # with world=: held-out seeds eval_seed_start .. + tune.eval_batch - 1
                           # (run_batch's seeds); training seeds start at 1,000,000 (1 + tune.seed)
resume: null               # checkpoint.pkl of a run with the same settings: go on from it

scene:                     # mfneupan_jax.sim.mjx_env.MjxSceneConfig (without world=)
  num_obstacles: 6         # obstacle slots
  obstacle_radius: 0.5     # m
  lidar_beams: 100
  lidar_angle_range: 3.1415926  # rad, centred on the heading
  lidar_range_max: 10.0    # m
  lidar_height: 0.5        # m
  dt: ${planner.step_time}
  steps: 120               # 12 s for a 20 m route
  route_length: 20.0       # m, straight along +x
  speed_min: 0.3           # m/s, movers' speed range
  speed_max: 1.0
  static_fraction: 0.25    # expected share of obstacles that stand still on the route
  robot_speed: ${planner.ref_speed}  # the speed the movers' crossings are timed for
  turn_rate: 0.0           # course changes per second of each mover (0: constant velocity)
  turn_angle: 1.5707963    # largest turn of one change (rad)
loss:                      # mfneupan_jax.sim.mjx_env.LossConfig
  progress_weight: 1.0     # mean distance to the goal over the route length
  collision_weight: 10.0   # softplus penalty on clearance below safe_distance
  control_weight: 0.0      # mean squared action
  path_weight: 0.0         # path driven over the route length
  safe_distance: 0.2       # m
  temperature: 0.05        # m, softness of the collision penalty
tune:                      # mfneupan_jax.tuning.TuneConfig
  names: [rho_1, eta]      # planner.weights fields tuned
  iterations: 20           # Adam steps
  learning_rate: 0.1       # Adam step size on log w
  sigma: 0.1               # smoothing scale on log w (about 10 % perturbations)
  pairs: 4                 # antithetic pairs per gradient estimate
  batch: 8                 # fresh scenes per iteration
  eval_batch: 32           # held-out scenes scored before and after
  seed: 0                  # scenes, perturbations and the held-out set
  max_grad_norm: 1.0       # the estimate is clipped to this global norm
  gradient: smoothed       # smoothed (antithetic Gaussian smoothing) | pathwise (jax.grad, truncated)
                           # | cmaes (evosax CMA-ES, 2 pairs candidates a generation, step sigma)
  truncation: 10           # pathwise: steps between gradient cuts (0: none)
  chunk: 256               # rollouts per compiled call (memory grows with it; a multiple of the devices)
planner_velocities: null   # true: the planner (mfneupan: perception) gets each lidar point's true
                           # obstacle velocity; null: true for neupan*, *_gtvel, false for mfneupan
                           # (with world=: by the planner's name, as run_batch: *_gtvel only)
devices: null              # local devices the rollouts are sharded over (null: as many as divide
                           # tune.batch; a CPU host has one per core, MFNEUPAN_SHARD_DEVICES=N: N)
out_dir: ${hydra:runtime.output_dir}   # tune_weights.json / .csv / .png, tuned_weights.yaml
progress_bar: true
plot: true

wandb:
  mode: disabled   # disabled | offline | online
  project: mfneupan-jax
  name: null
