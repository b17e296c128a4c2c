# Sod shock tube (1D, ideal gas gamma = 1.4, t = 0.2 s), equal-mass particles.
# The density spans 0.125..1 kg/m^3: the run config with wide density bounds is selected here.
defaults:
  - base_shock_tube
  - override /run@_global_.run: shock_tube
  - _self_
resolution: 800
t_end: 0.2
