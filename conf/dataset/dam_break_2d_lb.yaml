# @package _global_
# LagrangeBench's DAM 2D (2D_DAM_5740_20kevery100, made by JAX-SPH cases/db.py with
# cases/db.yaml) in torchsph: the same column, tank length, resolution, gravity and frames.
#   JAX-SPH (non-dimensional, rho_ref = 1)          here
#   column L x H = 2 x 1, dx = 0.02                 column 2 m x 1 m, H/dx = 50 (100 x 50 = 5,000 fluid)
#   tank L_wall x H_wall = 5.366 x 2, lid on top    tank 5.366 m x 2 m, open top (no lid: see below)
#   g_ext_magnitude = 1                             g = 1 m/s^2 (t* = t sqrt(g/H) = t / s)
#   u_ref = sqrt(2 g H), c_ref = 10 u_ref = 14.14   c0 = 14.142 m/s (the same Mach number)
#   dt = 0.0003 x write_every 100 = 0.03            frame_dt = 0.03 s, 401 frames, t_end = 12 s
#   one wall layer kept of three                    wall_layers_kept = 1
# Differences that remain: their tank is closed by a lid at 2 m (740 wall particles written,
# 5,740 in all); the dam_break scene has an open top, so 470 wall particles are written (5,470 in
# all) and the run-up jet (about 2-3 H high) rises past the walls' tops instead of hitting a lid.
# Their solver is JAX-SPH's (linear Tait EOS, artificial viscosity 0.1, viscosity 5e-5); this
# one keeps the dam_break scene's Tait gamma 7, density diffusion and kernel correction.
# Their trajectories differ only by a randomised, relaxed initial particle arrangement; here the
# column stays 2 x 1 and a small divergence-free initial velocity (0-0.05 m/s, 0-3.5 % of
# sqrt(2 g H)) is drawn per trajectory. Splits 50/25/25 as in theirs (100 trajectories, 2:1:1).
defaults:
  - override /scene: dam_break

scene:
  ambient_spray: true   # spray held at the ambient state (torchsph.spray): fewer retired particles, no elastic kicks
  H_over_dx: 50
  H: 1.0
  column_length: 2.0
  tank_length: 5.366
  tank_height: 2.0
  g: 1.0
  c0: 14.142

dataset:
  name: dam_break_2d_lb
  case: DAM
  num_train: 50
  num_valid: 25
  num_test: 25
  num_frames: 401
  frame_dt: 0.03
  wall_layers_kept: 1
  batch_size: auto   # CUDA: from free memory; CPUs: 1
  params:
    velocity_noise: {dist: uniform, low: 0.0, high: 0.05}   # m/s (sqrt(2 g H) = 1.41 m/s)
