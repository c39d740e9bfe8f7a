# GMM scatter prediction, the paper's simulation preset (mfneupan_jax.prediction.PredictionConfig).
mode: gmm                 # gmm | constant_velocity | none
num_steps: 20             # N virtual points per moving point
dt: 0.1                   # s per predicted step
speed_threshold: 0.3      # m/s; slower points get no virtual points
step_size: null           # null: |v| dt (point j is where the obstacle is after j steps)
means: [0.0, 0.1, -0.1]   # the 1-D GMM of the lateral offset (m)
variances: [0.002, 0.002, 0.002]
weights: [0.4, 0.3, 0.3]
