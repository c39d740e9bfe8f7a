# The project's own IR-SIM worlds (configs/worlds), start -> goal.
name: builtin
only: null   # optional subset of world names
worlds:
  - {name: corridor, world: configs/worlds/corridor.yaml, episodes: 1}
  - {name: random_static, world: configs/worlds/random_static.yaml, episodes: 10}
  - {name: random_dynamic, world: configs/worlds/random_dynamic.yaml, episodes: 10}
