# DUNE network (mfneupan_jax.dune.DuneConfig) and training (DuneTrainConfig).
net:
  hidden: 32
  depth: 5
  activation: tanh
  layer_norm: true
  features: margins
  input_scale: 10.0
  normalize: unit
  out_bias: 0.5
fit:
  num_points: 50000
  sample_range: 10.0
  near_fraction: 0.3
  near_power: 1.0
  near_range: 3.0
  steps: 6000
  batch_size: 2048
  lr: 0.005
  lr_final_fraction: 0.001
  warmup_steps: 100
  w_mu: 1.0
  w_dist: 1.0
  w_lam: 1.0
  w_obj: 1.0
  seed: 0
  val_points: 20000
  val_seed: 0
  log_every: 500
