# Held-out world (never used to choose a setting; docs/heldout_worlds.md): oncoming traffic in a
# 12 m wide, 60 m long corridor. 10 movers (radius 0.4-0.7 m, up to 0.8 m/s) wander inside the
# corridor's far 50 m, so the robot meets them head on and overtakes them; start -> goal along
# the corridor's centre line. Positions and goals are drawn from the seed.
world:
  width: 68
  height: 24
  offset: [-4, 0]
  step_time: 0.1
  sample_time: 0.1
  collision_mode: 'unobstructed_obstacles'  # the robot stops on contact, obstacles pass each other
  control_mode: 'auto'

robot:
  - kinematics: {name: 'diff'}
    shape: {name: 'rectangle', length: 1.6, width: 2.0}
    state: [0, 12, 0]
    goal: [60, 12, 0]
    vel_min: [-8, -3.14]
    vel_max: [8, 3.14]
    goal_threshold: 0.3
    plot: {show_trail: True, show_goal: True}
    sensors:
      - {type: 'lidar2d', range_min: 0, range_max: 10, angle_range: 3.1415926, number: 100, noise: False}

obstacle:
  - number: 2            # corridor walls (inner faces at y = 6 and y = 18)
    distribution: {name: 'manual'}
    shape:
      - {name: 'rectangle', length: 68, width: 1.0}
      - {name: 'rectangle', length: 68, width: 1.0}
    state: [[30, 5.5, 0], [30, 18.5, 0]]
  - number: 10           # movers in the corridor, >= 3 m apart, nothing within 8 m of the start
    distribution: {name: 'random', range_low: [8, 7.5, -3.14], range_high: [58, 16.5, 3.14], min_distance: 3.0}
    kinematics: {name: 'omni'}
    shape:
      - {name: 'circle', random_shape: true, radius_range: [0.4, 0.7]}
    behavior: {name: 'rvo', range_low: [8, 7.5, -3.14], range_high: [58, 16.5, 3.14], wander: True, vxmax: 0.8, vymax: 0.8, factor: 1.0}
    vel_min: [-0.8, -0.8]
    vel_max: [0.8, 0.8]
    arrive_mode: position
    goal_threshold: 0.3
    plot: {show_goal: False, show_arrow: True}
