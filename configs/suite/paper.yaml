# The paper's four simulation test cases (MfNeuPAN Sec. IV-A; configs/worlds/paper_case*.yaml):
# a 97.5 m straight route through seeded static and moving obstacles, difficulty rising from case 1
# to case 4. Episodes take 250-400 steps at 4 m/s (detours and waits more), so run with a higher
# step cap than run_suite's default:
#   python eval/run_suite.py suite=paper planners=[neupan_ref,mfneupan] max_steps=2500
# The paper's Tables I-III on these cases: python eval/paper_tables.py (configs/paper_tables.yaml).
# paper_case: the paper's test case number (eval/paper_tables.py puts the paper's numbers beside ours).
name: paper
only: null
worlds:
  - {name: case1, world: configs/worlds/paper_case1.yaml, route: configs/worlds/routes/paper_case1.yaml, episodes: 100, reference: false, paper_case: 1}
  - {name: case2, world: configs/worlds/paper_case2.yaml, route: configs/worlds/routes/paper_case2.yaml, episodes: 100, reference: false, paper_case: 2}
  - {name: case3, world: configs/worlds/paper_case3.yaml, route: configs/worlds/routes/paper_case3.yaml, episodes: 100, reference: false, paper_case: 3}
  - {name: case4, world: configs/worlds/paper_case4.yaml, route: configs/worlds/routes/paper_case4.yaml, episodes: 100, reference: false, paper_case: 4}
