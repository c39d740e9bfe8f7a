# Held-out world (never used to choose a setting; docs/heldout_worlds.md): a dense crowd. 24
# small movers (radius 0.3-0.6 m, up to 1.0 m/s) wander in a 21 m x 21 m square around the middle
# of the robot's diagonal route (42 m); no static obstacle. Positions and goals are drawn from the seed.
world:
  width: 44
  height: 44
  offset: [-2, -2]
  step_time: 0.1
  sample_time: 0.1
  collision_mode: 'unobstructed_obstacles'
  control_mode: 'auto'

robot:
  - kinematics: {name: 'diff'}
    shape: {name: 'rectangle', length: 1.6, width: 2.0}
    state: [3, 3, 0.785]
    goal: [33, 33, 0]
    vel_min: [-8, -3.14]
    vel_max: [8, 3.14]
    goal_threshold: 0.3
    plot: {show_trail: True, show_goal: True}
    sensors:
      - {type: 'lidar2d', range_min: 0, range_max: 10, angle_range: 3.1415926, number: 100, noise: False}

obstacle:
  - number: 24           # wanderers, >= 2.5 m apart, none within 4 m of the start or the goal corner
    distribution: {name: 'random', range_low: [8, 8, -3.14], range_high: [29, 29, 3.14], min_distance: 2.5}
    kinematics: {name: 'omni'}
    shape:
      - {name: 'circle', random_shape: true, radius_range: [0.3, 0.6]}
    behavior: {name: 'rvo', range_low: [8, 8, -3.14], range_high: [29, 29, 3.14], wander: True, vxmax: 1.0, vymax: 1.0, factor: 1.0}
    vel_min: [-1.0, -1.0]
    vel_max: [1.0, 1.0]
    arrive_mode: position
    goal_threshold: 0.3
    plot: {show_goal: False, show_arrow: True}
