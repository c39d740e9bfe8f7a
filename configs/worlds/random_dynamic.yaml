# MfNeuPAN-JAX world: 12 obstacles wandering with RVO (up to 0.8 m/s) across the robot's
# straight route, plus 3 static pillars; positions and goals are drawn from the seed.
world:
  width: 56
  height: 40
  offset: [-3, 0]
  step_time: 0.1
  sample_time: 0.1
  collision_mode: 'stop'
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
  - number: 12
    distribution: {name: 'random', range_low: [10, 8, -3.14], range_high: [42, 32, 3.14], min_distance: 3.0}
    kinematics: {name: 'omni'}
    shape:   # one entry per obstacle
      - {name: 'circle', radius: 0.5}
      - {name: 'circle', radius: 0.8}
      - {name: 'polygon', vertices: [[-0.6, -0.6], [0.6, -0.6], [0.6, 0.6], [-0.6, 0.6]]}
      - {name: 'circle', radius: 0.5}
      - {name: 'circle', radius: 0.8}
      - {name: 'polygon', vertices: [[-0.6, -0.6], [0.6, -0.6], [0.6, 0.6], [-0.6, 0.6]]}
      - {name: 'circle', radius: 0.5}
      - {name: 'circle', radius: 0.8}
      - {name: 'polygon', vertices: [[-0.6, -0.6], [0.6, -0.6], [0.6, 0.6], [-0.6, 0.6]]}
      - {name: 'circle', radius: 0.5}
      - {name: 'circle', radius: 0.8}
      - {name: 'polygon', vertices: [[-0.6, -0.6], [0.6, -0.6], [0.6, 0.6], [-0.6, 0.6]]}
    behavior: {name: 'rvo', range_low: [10, 8, -3.14], range_high: [42, 32, 3.14], wander: True, vxmax: 0.8, vymax: 0.8, factor: 1.0}
    vel_min: [-0.8, -0.8]
    vel_max: [0.8, 0.8]
    arrive_mode: position
    goal_threshold: 0.3
    plot: {show_goal: False, show_arrow: True}
  - number: 3
    distribution: {name: 'manual'}
    shape:
      - {name: 'circle', radius: 1.0}
    state: [[16, 26, 0], [27, 13, 0], [36, 24, 0]]
