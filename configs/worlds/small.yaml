# MfNeuPAN-JAX world: a tiny static room for smoke tests (8 m straight run, two obstacles
# beside the route that the lidar sees but the robot does not need to avoid).
world:
  width: 14
  height: 10
  offset: [-2, -5]
  step_time: 0.1
  sample_time: 0.1
  collision_mode: 'stop'
  control_mode: 'auto'

robot:
  - kinematics: {name: 'diff'}
    shape: {name: 'rectangle', length: 1.6, width: 2.0}
    state: [0, 0, 0]
    goal: [8, 0, 0]
    vel_min: [-8, -3.14]
    vel_max: [8, 3.14]
    goal_threshold: 0.3
    plot: {show_trail: True, show_goal: True}
    sensors:
      - {type: 'lidar2d', range_min: 0, range_max: 10, angle_range: 3.1415926, number: 100, noise: False}

obstacle:
  - number: 2
    distribution: {name: 'manual'}
    shape:
      - {name: 'circle', radius: 0.6}
      - {name: 'rectangle', length: 3.0, width: 0.8}
    state: [[4, 3.2, 0], [6, -3.4, 0]]
