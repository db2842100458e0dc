# A short scenario for tests and a first look (12 s of simulated time): two contacts at the end-effector.
# Schema: satellite_sim/scenario.py. Contact wrench at the ee_link origin, world axes, constant while it lasts.
description: "quick: two 15 N s / 12 N s contacts on the end-effector, ideal facility"
duration: 12.0                                         # s (simulated)
initial_joint_positions: [0.2, -0.6, 0.3, 1.4, -0.2, -0.9, 0.1]   # rad, the home pose of the experiments
contacts:
  # 15 N s along -x: under momentum dumping the CoM moves by J / d_c = 15 / 1080 = 13.9 mm and stays there.
  - {start: 1.0, duration: 0.5, force: [-30.0, 0.0, 0.0]}
  # 12 N s along +y, 6 s later: the CoM loop (time constants 1.4 s and 0.17 s) has settled by then.
  - {start: 6.0, duration: 0.4, force: [0.0, 30.0, 0.0]}
effects: ideal
