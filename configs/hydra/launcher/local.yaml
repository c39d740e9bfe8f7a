# One machine, jobs in parallel processes (hydra-joblib-launcher):
#   python eval/run_irsim.py -m hydra/launcher=local seed_start=0,100,200,300 episodes=100
defaults:
  - joblib

n_jobs: -1          # processes (-1: one per core); each job runs one process of XLA on one thread
prefer: processes
