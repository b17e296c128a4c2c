# @package _global_
# Small 3D dam break (conf/scene/dam_break_3d.yaml, SPHERIC Test 2 geometry with its obstacle and
# roof) at 10 particles across H = 0.55 m, one wall layer written, 101 frames 0.01 s apart (1 s),
# 20/5/5 trajectories. Drawn: the obstacle's position and a random low-mode initial velocity
# field in the x-z plane (geometry and initial state only, so members batch).
defaults:
  - override /scene: dam_break_3d

scene:
  resolution: 10

dataset:
  name: dam_break_3d
  case: DAM
  num_train: 20
  num_valid: 5
  num_test: 5
  num_frames: 101
  frame_dt: 0.01
  wall_layers_kept: 1
  batch_size: auto
  params:
    obstacle_x: {dist: uniform, low: 2.2, high: 2.8}      # m, obstacle centre
    velocity_noise: {dist: uniform, low: 0.0, high: 0.3}  # m/s
