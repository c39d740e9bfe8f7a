# One Markdown table comparing tuner runs (train/tune_weights.py run directories or their JSONs):
#   python train/tuning_table.py runs=[outputs/a,outputs/b,outputs/c] out=results/tuning.md
runs: ???          # run directories (with tune_weights.json) or tune_weights.json paths
out: null          # Markdown path (+ .json of the rows); default <hydra run dir>/tuning_table.md
