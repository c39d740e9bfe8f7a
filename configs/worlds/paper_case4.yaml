# Paper test case 4, the hardest: 6 large static blocks (convex, radius 2.0-2.8 m) on the route,
# where a reactive single-frame planner parks, among 18 smaller static (radius 0.6-1.2 m) and 12
# RVO movers (radius 0.4-1.0 m, up to 0.7 m/s): the largest obstacles and the most of them, seeded.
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
  - number: 6    # large static blocks on the route (|y - 20| <= 5 m), >= 12 m apart
    distribution: {name: 'random', range_low: [14, 15, -3.14], range_high: [84, 25, 3.14], min_distance: 12.0}
    shape:
      - {name: 'polygon', random_shape: true, is_convex: true, center_range: [0, 0, 0, 0], avg_radius_range: [2.0, 2.8], irregularity_range: [0.2, 0.5], num_vertices_range: [4, 7]}
  - number: 18   # static circles and convex polygons, >= 6 m apart
    distribution: {name: 'random', range_low: [6, 10, -3.14], range_high: [91.5, 30, 3.14], min_distance: 6.0}
    shape:
      - {name: 'circle', random_shape: true, radius_range: [0.6, 1.2]}
      - {name: 'polygon', random_shape: true, is_convex: true, center_range: [0, 0, 0, 0], avg_radius_range: [0.6, 1.2], irregularity_range: [0.2, 0.6], num_vertices_range: [4, 8]}
      - {name: 'circle', random_shape: true, radius_range: [0.6, 1.2]}
  - number: 12   # movers wandering over the field
    distribution: {name: 'random', range_low: [6, 8, -3.14], range_high: [91.5, 32, 3.14], min_distance: 4.0}
    kinematics: {name: 'omni'}
    shape:
      - {name: 'circle', random_shape: true, radius_range: [0.4, 1.0]}
    behavior: {name: 'rvo', range_low: [6, 8, -3.14], range_high: [91.5, 32, 3.14], wander: True, vxmax: 0.7, vymax: 0.7, factor: 1.0}
    vel_min: [-0.7, -0.7]
    vel_max: [0.7, 0.7]
    arrive_mode: position
    goal_threshold: 0.3
    plot: {show_goal: False, show_arrow: True}
