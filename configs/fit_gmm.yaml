# eval/fit_gmm.py: fit the prediction GMM from lateral deviations of moving obstacles.
world: ../shared/anchors/irsim_worlds/dyna_obs/env.yaml  # recorded when trajectories is null
trajectories: null      # .npz of (T_i, 2) arrays; null = record the world's moving obstacles
episodes: 3             # recorded episodes (robot held still)
seed_start: 0
steps: 300              # steps per recorded episode
dt: 0.1                 # s between samples
horizon: 5              # deviations from the constant-velocity line over 1..horizon steps
min_speed: 0.3          # m/s; only starts faster than this give deviations
n_components: 3         # GMM components
seed: 0                 # scikit-learn GaussianMixture seed
out: results/gmm_fitted.yaml
