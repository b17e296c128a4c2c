# Sod shock tube (1D, ideal gas gamma = 1.4, t = 0.2 s), equal-mass particles.
# The density spans 0.125..1 kg/m^3 (outside the default bounds 0.5..2 rho0): run it with the
# wide-bounds run config,  python -m torchsph scene=shock_tube run=shock_tube
defaults:
  - base_shock_tube
  - _self_
resolution: 800
t_end: 0.2
