# A Slurm cluster (pip install hydra-submitit-launcher, or the [slurm] extra): one array task per
# job of the sweep; docs/usage.md, "Sweeps on a cluster".
#   python eval/run_irsim.py -m hydra/launcher=slurm hydra.launcher.partition=cpu \
#       seed_start='range(0,10000,100)' episodes=100
defaults:
  - submitit_slurm

timeout_min: 240    # per job (100 episodes of mfneupan take about 15 min on one core)
cpus_per_task: 1    # the entry points run XLA on one thread
mem_gb: 4
nodes: 1
tasks_per_node: 1
array_parallelism: 256  # jobs running at once
partition: null     # your cluster's partition
