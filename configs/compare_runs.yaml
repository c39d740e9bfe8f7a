# Paired comparison of two runs: `python eval/compare_runs.py a=<baseline.json> b=<variant.json>`
a: ???              # run_irsim.py / run_suite.py JSON, or a sweep directory (relative to where you launch)
b: ???
planner_a: null     # the planner's cells, where a suite file holds several planners
planner_b: null
name_a: null        # column names in the Markdown table (default: the file names)
name_b: null
split_by: null      # a numeric episode field of b (e.g. stall_break_steps): also compare on its = 0 and > 0 seeds
paired: true        # false: compare as samples (two simulators: the same seed is another scene there)
confidence: 0.95    # Wilson and bootstrap interval level
bootstrap: 2000     # resamples for the path-ratio interval (0: none)
seed: 0             # bootstrap generator seed
out: null           # JSON path (+ .csv of the per-seed rows); default <hydra run dir>/compare.json
plot: true          # one PNG per world beside it: <out>_<world>.png
