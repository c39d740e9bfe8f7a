# Batched closed loop in MJX (eval/run_batch.py): the episodes of an IR-SIM world YAML, side by side.
#   python eval/run_batch.py world=PATH_OR_NAME planner=mfneupan episodes=1000
# Without arguments: the multi-frame planner in the built-in dynamic world, 8 episodes.
defaults:
  - planner: mfneupan
  - robot: diff
  # planner=mfneupan's prediction mode, as in run_irsim.yaml
  - prediction: none
  # suite=reference|builtin|paper: every world of a configs/suite/ file (its routes and episode
  # counts) in one JSON of cells, as eval/run_suite.py writes; null: the single world= below
  - suite: null
  - _self_

world: random_dynamic  # an IR-SIM YAML path, or a shipped world in configs/worlds/
route: null            # YAML with ipath.waypoints (reference_planner.yaml format); null: start -> the world's goal
episodes: 8
seed_start: 0          # seeds seed_start .. seed_start + episodes - 1 (each seed: jax.random.PRNGKey(seed))
batch: 32              # episodes side by side (slots; an ended episode's slot takes the next seed)
chunk: 128             # episodes per compiled call (equal chunks; one progress-bar step each)
max_steps: 1000        # steps before an episode is a timeout
arrive_threshold: 0.1  # success radius around the route end (m), as run_irsim.yaml
devices: null          # local devices the chunk's queue is split over (null: all that divide
                       # batch; a CPU host has one per core, MFNEUPAN_SHARD_DEVICES=N for N)
out: null              # JSON path; default <hydra run dir>/batch_<world>_<planner>.json (+ .csv, .png)
plot: true             # PNG next to the JSON: robot paths and path length per seed, by outcome
record_trajectory: false  # poses, route and start obstacles per episode in the JSON
controller: null       # registry name; null = the planner group choice
progress_bar: true
