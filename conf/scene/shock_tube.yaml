# Sod shock tube (1D, ideal gas gamma = 1.4, t = 0.2 s), equal-mass particles.
# The density spans 0.125..1 kg/m^3, outside the default bounds 0.5..2 rho0: the scene brings
# the wide-bounds run config run/shock_tube.yaml (density_bounds 0.05..20) with it.
defaults:
  - base_shock_tube
  - override /run@_global_.run: shock_tube
  - _self_
resolution: 800
t_end: 0.2
