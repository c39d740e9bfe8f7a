# Fitted by eval/fit_gmm.py from 86019 lateral deviations (60 trajectories):
#   python eval/fit_gmm.py world=../shared/anchors/irsim_worlds/dyna_obs/env.yaml episodes=3 seed_start=0 steps=300 dt=0.1 horizon=5 min_speed=0.3 n_components=3 seed=0
defaults:
- gmm
- _self_
means:
- -1.4375587761901093e-06
- -0.0015953883023867065
- -0.0019854859305477126
variances:
- 1.1260727883031792e-06
- 9.658563995882893e-05
- 0.002058556011149966
weights:
- 0.8565253867330552
- 0.1026456972567765
- 0.04082891601016826
