# The report's 2D dam break: tank 5.366 m, water column 2 m x 1 m, Tait (gamma 7, c0 50 m/s).
defaults:
  - base_dam_break
  - override /solver@_global_.solver: dam_break   # CFL 0.75 (conf/solver/dam_break.yaml)
  - _self_
H_over_dx: 40
t_end: 1.6    # s, t* = t sqrt(g/H) = 5.0: past the impact on the right wall (t* ~ 2.4) into the plateau of P1 (t* 4-5)
