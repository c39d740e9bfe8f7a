# Held-out worlds (configs/worlds/heldout_*.yaml): scenes written after the planner's settings
# were chosen and never used to choose one, for an honest check of how the presets carry over
# (docs/heldout_worlds.md). Start -> goal routes; 100 seeds each.
#   python eval/run_batch.py suite=heldout planner=mfneupan batch=16 chunk=100
name: heldout
only: null   # optional subset of world names
worlds:
  - {name: traffic, world: configs/worlds/heldout_traffic.yaml, episodes: 100, reference: false}
  - {name: crowd, world: configs/worlds/heldout_crowd.yaml, episodes: 100, reference: false}
  - {name: warehouse, world: configs/worlds/heldout_warehouse.yaml, episodes: 100, reference: false}
