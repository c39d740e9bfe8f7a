# The paper's Tables I-III (MfNeuPAN Sec. IV-A) on its four test cases (suite=paper):
#   python eval/paper_tables.py                       # 100 seeds per cell, one process
#   python eval/paper_tables.py workers=2 episodes=20 out_dir=results/paper
#   python eval/paper_tables.py tables.II.cases=[case1,case2]   # the cases the paper's table lists
# Each (case, planner variant) cell runs once, however many tables show it (cells whose composed
# planner configs are identical share their episodes). Writes paper_tables.json (every episode),
# paper_tables.md and paper_tables.png to out_dir (default: the hydra run directory).
defaults:
  - suite: paper
  - robot: diff
  - _self_

episodes: 100          # seeds seed_start .. seed_start + episodes - 1 per cell (all cases)
seed_start: 0
max_steps: 2500        # a 97.5 m route at 4 m/s is 250-400 steps; detours and waits take more
arrive_threshold: 0.1  # success radius around the route end (m), as run_irsim.py
workers: 1             # processes running cells in parallel (spawned; results identical to 1; engine=irsim)
engine: irsim          # irsim (IR-SIM, one step at a time) | mjx (eval/run_batch.py's batch engine: faster;
                       # a seed draws a different scene than in IR-SIM, the same for every planner)
batch: 16              # engine=mjx: episodes side by side (slots over the host's devices)
chunk: 128             # engine=mjx: episodes per compiled call
confidence: 0.95       # Wilson and bootstrap intervals
n_boot: 2000           # bootstrap resamples (seeded: deterministic)
out_dir: null          # default: the hydra run directory
reuse: []              # earlier paper_tables.json files (or a stopped run's paper_tables.partial.json): the
                       # episodes of a cell with the same world, route, planner config and run settings
                       # (engine, batch, chunk, max_steps, ...) are taken from them seed by seed, and only
                       # the other seeds run (same code assumed; the report names each cell's sources)
progress_bar: true
log_level: ERROR       # IR-SIM's own logger

# Planner variants: a configs/planner option plus overrides of run_irsim.py's composition
# (`prediction=...` picks planner=mfneupan's prediction group, `planner.ref_speed=5`, ...).
# A variant whose planner is not available (no configs/planner/<planner>.yaml or no registered
# controller) is left out of the tables with a note.
variants:
  neupan_ref: {planner: neupan_ref, overrides: []}   # the reference NeuPAN (single frame)
  mfneupan: {planner: mfneupan, overrides: []}       # this project's default: prediction=none
  mfneupan_none: {planner: mfneupan, overrides: [prediction=none]}
  mfneupan_cv: {planner: mfneupan, overrides: [prediction=constant_velocity]}
  mfneupan_gmm: {planner: mfneupan, overrides: [prediction=gmm]}
  mfneupan_gmm_real: {planner: mfneupan, overrides: [prediction=gmm_real]}          # the paper's real-world preset
  mfneupan_gmm_ti: {planner: mfneupan, overrides: [prediction=gmm, planner.multiframe.mode=time_indexed]}
  mfneupan_eta0: {planner: mfneupan, overrides: [planner.multiframe.weight_beta=0]}  # no eta_j velocity weights
  dwa: {planner: dwa, overrides: []}

# Tables: suite case names, and per column a variant and the paper's column it stands beside
# (mfneupan_jax.sim.paper.PAPER_TABLES; null: none); optional compare: all (paired comparisons of
# every two columns, the default) or first (each column against the first). The paper lists cases
# 1-2 only in Tables II and III; here every table runs on all four cases.
tables:
  I:
    title: single frame (NeuPAN) vs multi-frame (MfNeuPAN)
    cases: [case1, case2, case3, case4]
    columns:
      - {variant: neupan_ref, paper: NeuPAN}
      - {variant: mfneupan, paper: MfNeuPAN}
    left_out: []
    compare: all
  II:
    title: prediction methods (MfNeuPAN)
    cases: [case1, case2, case3, case4]
    columns:
      - {variant: mfneupan_none, paper: No Prediction}
      - {variant: mfneupan_cv, paper: Constant Velocity Model}
      - {variant: mfneupan_gmm, paper: GMM Model}
    left_out: []
    compare: all
  III:
    title: other local planners
    cases: [case1, case2, case3, case4]
    columns:
      - {variant: dwa, paper: DWA}
      - {variant: neupan_ref, paper: NeuPAN}
      - {variant: mfneupan, paper: MfNeuPAN}
    left_out: [RDA Planner]   # no RDA planner in this project
    compare: all
