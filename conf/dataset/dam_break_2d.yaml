# @package _global_
# 2D dam break at the LagrangeBench DAM 2D size: a 100 x 50 column (5,000 fluid particles) at
# dx = 0.02 H in the 5.366 H x 3 H tank of conf/scene/dam_break.yaml, one wall layer written
# (three simulated), 401 frames 0.01 s apart (4 s), 50/25/25 trajectories. Drawn per trajectory:
# the column's aspect ratio (length / height) at a fixed particle count, and the amplitude of a
# random divergence-free low-mode initial velocity field (torchsph/dataset/generate.py).
defaults:
  - override /scene: dam_break

scene:
  ambient_spray: true   # spray held at the ambient state (torchsph.spray): fewer retired particles, no elastic kicks
  H_over_dx: 50

dataset:
  name: dam_break_2d
  case: DAM
  num_train: 50
  num_valid: 25
  num_test: 25
  num_frames: 401
  frame_dt: 0.01
  wall_layers_kept: 1
  batch_size: auto   # CUDA: from free memory; CPUs: 1
  params:
    column_aspect: {dist: uniform, low: 1.0, high: 3.0}     # 2:1 is the reference column
    velocity_noise: {dist: uniform, low: 0.0, high: 0.5}    # m/s (sqrt(g H) = 3.1 m/s)
