# Route of the paper's test case 2 (configs/worlds/paper_case2.yaml): a straight 97.5 m line
# from the start to the goal (the paper's optimum), with the reference NeuPAN's MPC, robot and
# weight settings of its dynamic examples (dyna_non_obs/reference_planner.yaml); planner=neupan_ref
# reads them (from_route), the other planners keep their own. (Routes live in this subfolder:
# every configs/worlds/*.yaml is an IR-SIM world.)
receding: 10
step_time: 0.1
ref_speed: 4
collision_threshold: 0.1

robot:
  kinematics: 'diff'
  max_speed: [8, 3]
  max_acce: [8, 3]
  length: 1.6
  width: 2.0

ipath:
  waypoints: [[0, 20, 0], [97.5, 20, 0]]
  curve_style: 'line'
  min_radius: 4.0
  arrive_threshold: 0.1

pan:
  iter_num: 2
  dune_max_num: 100
  nrmp_max_num: 10
  iter_threshold: 0.1

adjust:
  q_s: 0.5
  p_u: 1.0
  eta: 15.0
  d_max: 1.0
  d_min: 0.1
  bk: 1.0
