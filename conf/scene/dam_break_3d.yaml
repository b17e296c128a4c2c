# SPHERIC Test 2 (Kleefsman 2005): 3D dam break on a box obstacle, probes P1, P3 on the obstacle.
defaults:
  - base_dam_break_3d
  - _self_
resolution: 20
t_end: 1.5
