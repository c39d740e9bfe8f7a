# Latency benchmark: `python eval/bench_latency.py out=results/bench.json`
defaults:
  - planner: neupan
  - robot: diff
  - train: dune
  - _self_

out: null            # JSON path; default <hydra run dir>/bench_latency.json
checkpoint: null     # DUNE checkpoint directory; null = the shipped default
num_points: 100      # obstacle points per step
repeats: 300         # timed calls per measurement (after warm-up)
warmup: 20           # untimed calls before each measurement
batches: [1, 64, 512]  # vmapped throughput batch sizes
batch_repeats: 10    # timed calls per throughput batch size
qpax_batches: [1, 64, 256]  # qpax vs nrmp.solve on the NRMP QP ([] skips it; needs pip install qpax)
mjx_batches: [1, 16]  # batched MJX closed-loop rollouts (mfneupan_jax.sim.mjx_env); [] skips them
mjx_steps: 50         # control steps per rollout
mjx_repeats: 3        # timed rollouts per batch size
mjx_planners: [neupan, mfneupan]  # single frame; MfNeuPAN with perception in the loop
time_perception: true  # also time perception + prediction (scan and 3-D cloud)
train_dune: true     # also train DUNE with train/dune and report time and accuracy
