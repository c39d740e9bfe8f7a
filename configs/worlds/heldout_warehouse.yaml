# Held-out world (never used to choose a setting; docs/heldout_worlds.md): a warehouse floor.
# 10 static shelves (1.2 m x 4 m) staggered on both sides of a 50 m route, 4 m apart along it,
# and 6 diff-drive movers (radius 0.5 m, up to 1.0 m/s) wandering between them; start -> goal.
# Mover positions and goals are drawn from the seed.
world:
  width: 58
  height: 40
  offset: [-4, 0]
  step_time: 0.1
  sample_time: 0.1
  collision_mode: 'unobstructed_obstacles'
  control_mode: 'auto'

robot:
  - kinematics: {name: 'diff'}
    shape: {name: 'rectangle', length: 1.6, width: 2.0}
    state: [0, 20, 0]
    goal: [50, 20, 0]
    vel_min: [-8, -3.14]
    vel_max: [8, 3.14]
    goal_threshold: 0.3
    plot: {show_trail: True, show_goal: True}
    sensors:
      - {type: 'lidar2d', range_min: 0, range_max: 10, angle_range: 3.1415926, number: 100, noise: False}

obstacle:
  - number: 10           # shelves: on the route's sides (y 15.5..19.5, 20.5..24.5) and further out
    distribution: {name: 'manual'}
    shape:
      - {name: 'rectangle', length: 1.2, width: 4.0}
    state: [[10, 17.5, 0], [18, 22.5, 0], [26, 17.5, 0], [34, 22.5, 0], [42, 17.5, 0],
            [14, 27.5, 0], [22, 12.5, 0], [30, 27.5, 0], [38, 12.5, 0], [46, 27.5, 0]]
  - number: 6            # movers, >= 4 m apart
    distribution: {name: 'random', range_low: [8, 8, -3.14], range_high: [46, 32, 3.14], min_distance: 4.0}
    kinematics: {name: 'diff'}
    shape:
      - {name: 'circle', radius: 0.5}
    behavior: {name: 'rvo', range_low: [8, 8, -3.14], range_high: [46, 32, 3.14], wander: True, vxmax: 1.0, vymax: 1.0}
    vel_min: [-1.0, -3.14]
    vel_max: [1.0, 3.14]
    arrive_mode: position
    goal_threshold: 0.3
    plot: {show_goal: False, show_arrow: True}
