# @package _global_
# 2D pressure wave in a free-surface mercury square (conf/scene/pressure_wave.yaml) at dx = 1 mm
# (10,000 particles), 51 frames 2 us apart (100 us), 50/25/25 trajectories. Drawn per trajectory:
# the deposition's peak pressure, width sigma, centre and pulse length. These change the scene's
# terms, so the members run solo (batch_size 1).
defaults:
  - override /scene: pressure_wave

scene:
  dx: 0.001

dataset:
  name: pressure_wave_2d
  case: PWV
  num_train: 50
  num_valid: 25
  num_test: 25
  num_frames: 51
  frame_dt: 2.0e-6
  batch_size: 1
  fields: [velocity, density, pressure]   # a dataset of the fields, not only of the positions
  params:
    peak_pressure: {dist: uniform, low: 5.0e6, high: 3.0e7}   # Pa
    sigma: {dist: uniform, low: 0.003, high: 0.008}            # m
    centre_x: {dist: uniform, low: -0.02, high: 0.02}          # m, from the square's centre
    centre_y: {dist: uniform, low: -0.02, high: 0.02}          # m
    pulse_length: {dist: choice, choices: [0.0, 5.0e-6, 1.0e-5]}   # s (0: instantaneous)
