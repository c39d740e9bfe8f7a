# The reference NeuPAN's IR-SIM example worlds (../shared/anchors/irsim_worlds), each with the
# route the reference followed; seeds 0-9 for the worlds with random obstacles.
name: reference
only: null   # optional subset of world names
worlds:
  - {name: convex_obs, world: ../shared/anchors/irsim_worlds/convex_obs/env.yaml, route: ../shared/anchors/irsim_worlds/convex_obs/reference_planner.yaml, episodes: 1, reference: true}
  - {name: corridor, world: ../shared/anchors/irsim_worlds/corridor/env.yaml, route: ../shared/anchors/irsim_worlds/corridor/reference_planner.yaml, episodes: 1, reference: true}
  - {name: pf_obs, world: ../shared/anchors/irsim_worlds/pf_obs/env.yaml, route: ../shared/anchors/irsim_worlds/pf_obs/reference_planner.yaml, episodes: 1, reference: true}
  - {name: non_obs, world: ../shared/anchors/irsim_worlds/non_obs/env.yaml, route: ../shared/anchors/irsim_worlds/non_obs/reference_planner.yaml, episodes: 10, reference: true}
  - {name: dyna_obs, world: ../shared/anchors/irsim_worlds/dyna_obs/env.yaml, route: ../shared/anchors/irsim_worlds/dyna_obs/reference_planner.yaml, episodes: 10, reference: true}
  - {name: dyna_non_obs, world: ../shared/anchors/irsim_worlds/dyna_non_obs/env.yaml, route: ../shared/anchors/irsim_worlds/dyna_non_obs/reference_planner.yaml, episodes: 10, reference: true}
