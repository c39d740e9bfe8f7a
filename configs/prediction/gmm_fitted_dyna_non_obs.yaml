# Fitted by eval/fit_gmm.py from 48848 lateral deviations (33 trajectories):
#   python eval/fit_gmm.py world=../shared/anchors/irsim_worlds/dyna_non_obs/env.yaml episodes=3 seed_start=0 steps=300 dt=0.1 horizon=5 min_speed=0.3 n_components=3 seed=0
defaults:
- gmm
- _self_
means:
- -1.8511008306810277e-05
- -0.0013846589526791797
- -0.006836290053017143
variances:
- 1.3534355857778925e-06
- 0.00016231159194046474
- 0.01712740967180868
weights:
- 0.4996742431401691
- 0.33237055792375525
- 0.16795519893607563
