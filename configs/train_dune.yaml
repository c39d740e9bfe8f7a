# Train DUNE for a robot: `python train/train_dune.py [robot=diff] [train.fit.steps=...] [out_dir=...]`
defaults:
  - train: dune
  - robot: diff
  - _self_

# Where the checkpoint (params.msgpack + meta.json) goes. Default: the hydra run directory.
# Set out_dir to mfneupan_jax/checkpoints/diff_default to refresh the shipped checkpoint.
out_dir: ${hydra:runtime.output_dir}/dune
progress_bar: true
plot: true         # training curves (loss terms, learning rate) as dune_training.png + .json in the run dir

wandb:
  mode: disabled   # disabled | offline | online
  project: mfneupan-jax
  name: null
