# eval/fit_gmm.py: fit the prediction GMM from lateral deviations of moving obstacles.
world: ../shared/anchors/irsim_worlds/dyna_obs/env.yaml
trajectories: null      # .npz of (T_i, 2) arrays; null = record the world's moving obstacles
episodes: 3
seed_start: 0
steps: 300
dt: 0.1
horizon: 5              # deviations from the constant-velocity line over 1..horizon steps
min_speed: 0.3
n_components: 3
seed: 0
out: results/gmm_fitted.yaml
