# DUNE network (mfneupan_jax.dune.DuneConfig) and training (DuneTrainConfig).
net:
  hidden: 32              # width of the hidden layers
  depth: 5                # hidden layers
  activation: tanh        # tanh | relu | gelu | alternate
  layer_norm: true        # LayerNorm before each hidden activation
  features: margins       # position (p / input_scale) | margins (also the edge margins G p - h)
  input_scale: 10.0       # metres that map to 1 at the input
  normalize: unit         # unit: mu / ||G^T mu|| | clip: mu / max(1, ||G^T mu||); both dual feasible
  out_bias: 0.5           # initial output bias (no dead output ReLU at the start)
fit:
  num_points: 50000       # training points, all outside the robot
  sample_range: 10.0      # m, half-width of the uniform sampling square
  near_fraction: 0.3      # share sampled within near_range of the robot instead
  near_power: 1.0         # distance of the near share: near_range * u ** near_power
  near_range: 3.0         # m
  steps: 6000             # optimiser steps
  batch_size: 2048        # points per step (0: full batch)
  lr: 0.005               # initial Adam learning rate
  lr_final_fraction: 0.001  # cosine decay to lr * this
  warmup_steps: 100       # linear warm-up steps
  w_mu: 1.0               # weights of the four loss terms
  w_dist: 1.0
  w_lam: 1.0
  w_obj: 1.0
  seed: 0                 # data, initial weights and batches
  val_points: 20000       # uniform validation points (those outside the robot count)
  val_seed: 0             # numpy seed of the validation points
  log_every: 500          # steps between progress callbacks (one jitted lax.scan chunk)
