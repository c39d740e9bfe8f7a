# Paper test case 1 (MfNeuPAN Sec. IV-A): a 97.5 m straight run through sparse, small obstacles:
# 15 static (radius 0.3-0.8 m) and 6 RVO movers (radius 0.3-0.6 m, up to 0.5 m/s), seeded.
world:
  width: 105
  height: 40
  offset: [-4, 0]
  step_time: 0.1
  sample_time: 0.1
  collision_mode: 'unobstructed_obstacles'  # the robot stops on contact, obstacles pass each other
  control_mode: 'auto'

robot:
  - kinematics: {name: 'diff'}
    shape: {name: 'rectangle', length: 1.6, width: 2.0}
    state: [0, 20, 0]
    goal: [97.5, 20, 0]
    vel_min: [-8, -3.14]
    vel_max: [8, 3.14]
    goal_threshold: 0.3
    plot: {show_trail: True, show_goal: True}
    sensors:
      - {type: 'lidar2d', range_min: 0, range_max: 10, angle_range: 3.1415926, number: 100, noise: False, has_velocity: True}

# Obstacle centres keep x in [6, 91.5]: nothing within 4 m of the start (x = 0) or the goal
# (x = 97.5), movers included (their wander goals stay in the same box).
obstacle:
  - number: 15   # static circles and convex polygons, >= 5 m apart
    distribution: {name: 'random', range_low: [6, 10, -3.14], range_high: [91.5, 30, 3.14], min_distance: 5.0}
    shape:
      - {name: 'circle', random_shape: true, radius_range: [0.3, 0.8]}
      - {name: 'polygon', random_shape: true, is_convex: true, center_range: [0, 0, 0, 0], avg_radius_range: [0.3, 0.8], irregularity_range: [0.2, 0.6], num_vertices_range: [4, 8]}
      - {name: 'circle', random_shape: true, radius_range: [0.3, 0.8]}
  - number: 6   # movers wandering over the field
    distribution: {name: 'random', range_low: [6, 8, -3.14], range_high: [91.5, 32, 3.14], min_distance: 4.0}
    kinematics: {name: 'omni'}
    shape:
      - {name: 'circle', random_shape: true, radius_range: [0.3, 0.6]}
    behavior: {name: 'rvo', range_low: [6, 8, -3.14], range_high: [91.5, 32, 3.14], wander: True, vxmax: 0.5, vymax: 0.5, factor: 1.0}
    vel_min: [-0.5, -0.5]
    vel_max: [0.5, 0.5]
    arrive_mode: position
    goal_threshold: 0.3
    plot: {show_goal: False, show_arrow: True}
