# @package _global_
# 2D periodic flow in the unit box (conf/scene/taylor_green.yaml physics, Re = 100 at U = 1 m/s),
# 50 x 50 particles, started from a random divergence-free periodic field with wavenumbers up to
# flow_modes (max speed U); 126 frames 0.008 s apart (1 s), 50/25/25 trajectories. Periodic
# scenes run solo.
defaults:
  - override /scene: taylor_green

scene:
  resolution: 50

dataset:
  name: taylor_green_2d
  case: TGV
  num_train: 50
  num_valid: 25
  num_test: 25
  num_frames: 126
  frame_dt: 0.008
  batch_size: 1
  params:
    flow_modes: {dist: choice, choices: [1, 2, 3]}
    U: {dist: uniform, low: 0.5, high: 1.0}   # m/s (changes nu = U L / Re: the terms differ per member)
