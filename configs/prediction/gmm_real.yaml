# GMM scatter prediction, the paper's real-world preset.
defaults:
  - gmm
  - _self_
means: [0.0, 0.05, 0.1]
variances: [0.01, 0.01, 0.01]
weights: [0.3, 0.5, 0.2]
