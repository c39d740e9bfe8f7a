# GMM scatter prediction, the paper's simulation preset (mfneupan_jax.prediction.PredictionConfig).
mode: gmm
num_steps: 20
dt: 0.1
speed_threshold: 0.3
step_size: null           # null: |v| dt (point j is where the obstacle is after j steps)
means: [0.0, 0.1, -0.1]
variances: [0.002, 0.002, 0.002]
weights: [0.4, 0.3, 0.3]
