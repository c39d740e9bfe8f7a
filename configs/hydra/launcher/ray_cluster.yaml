# A running Ray cluster (pip install hydra-ray-launcher; `ray start --head` on the head node,
# `ray start --address=HEAD:6379` on the others): one Ray task per job of the sweep.
#   python eval/run_irsim.py -m hydra/launcher=ray_cluster seed_start='range(0,10000,100)' episodes=100
defaults:
  - ray

ray:
  init:
    address: auto   # join the running cluster (null: start a local one)
  remote:
    num_cpus: 1     # one core per job
