# MfNeuPAN-JAX world: a field of 14 static obstacles (circles and random convex-ish polygons)
# placed at random (seeded) between the start and the goal, at least 5 m apart (centre to centre).
world:
  width: 56
  height: 36
  offset: [-3, 0]
  step_time: 0.1
  sample_time: 0.1
  collision_mode: 'stop'
  control_mode: 'auto'

robot:
  - kinematics: {name: 'diff'}
    shape: {name: 'rectangle', length: 1.6, width: 2.0}
    state: [0, 18, 0]
    goal: [50, 18, 0]
    vel_min: [-8, -3.14]
    vel_max: [8, 3.14]
    goal_threshold: 0.3
    plot: {show_trail: True, show_goal: True}
    sensors:
      - {type: 'lidar2d', range_min: 0, range_max: 10, angle_range: 3.1415926, number: 100, noise: False}

obstacle:
  - number: 14
    distribution: {name: 'random', range_low: [9, 8, -3.14], range_high: [42, 28, 3.14], min_distance: 5.0}
    shape:
      - {name: 'circle', radius: 0.8}
      - {name: 'circle', radius: 1.2}
      - {name: 'polygon', random_shape: true, center_range: [0, 0, 0, 0], avg_radius_range: [0.6, 1.2], irregularity_range: [0.4, 0.8]}
