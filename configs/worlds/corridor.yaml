# MfNeuPAN-JAX world: a static 10 m wide corridor with three baffles that force a slalom.
# Straight route start -> goal (y = 12); each baffle leaves a gap of ~5.5 m on the other side.
world:
  width: 64
  height: 24
  offset: [-4, 0]
  step_time: 0.1
  sample_time: 0.1
  collision_mode: 'stop'
  control_mode: 'auto'

robot:
  - kinematics: {name: 'diff'}
    shape: {name: 'rectangle', length: 1.6, width: 2.0}
    state: [0, 12, 0]
    goal: [56, 12, 0]
    vel_min: [-8, -3.14]
    vel_max: [8, 3.14]
    goal_threshold: 0.3
    plot: {show_trail: True, show_goal: True}
    sensors:
      - {type: 'lidar2d', range_min: 0, range_max: 10, angle_range: 3.1415926, number: 100, noise: False}

obstacle:
  - number: 2            # corridor walls (inner faces at y = 7 and y = 17)
    distribution: {name: 'manual'}
    shape:
      - {name: 'rectangle', length: 66, width: 1.0}
      - {name: 'rectangle', length: 66, width: 1.0}
    state: [[28, 6.5, 0], [28, 17.5, 0]]
  - number: 3            # baffles: bottom (y 7..11.5), top (y 12.5..17), tilted block
    distribution: {name: 'manual'}
    shape:
      - {name: 'rectangle', length: 1.0, width: 4.5}
      - {name: 'rectangle', length: 1.0, width: 4.5}
      - {name: 'rectangle', length: 4.0, width: 1.2}
    state: [[14, 9.25, 0], [28, 14.75, 0], [42, 9.6, 0.6]]
  - number: 1            # a pillar near the exit
    distribution: {name: 'manual'}
    shape:
      - {name: 'circle', radius: 0.7}
    state: [[50, 14.6, 0]]
