# Batch evaluation of a scenario suite: `python eval/run_suite.py [suite=reference|builtin] [planners=[...]]`
defaults:
  - suite: reference
  - robot: diff
  - _self_

planners: [neupan, mfneupan]  # options of configs/planner/
max_steps: 1000               # steps before an episode is a timeout
arrive_threshold: 0.1         # success radius around the route end (m)
baseline: ../shared/anchors/neupan_irsim_baseline.json  # reference numbers (relative to the repo root)
out: null                     # JSON path; default <hydra run dir>/suite_<name>.json (+ .csv, .md)
progress_bar: true
