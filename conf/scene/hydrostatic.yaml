# Water at rest in a 1 m x 1 m tank (H = 1 m); long version: scene.t_star_end=100.
defaults:
  - base_hydrostatic
  - _self_
resolution: 20
t_end: 3.193   # s, t* = 10; long version: scene.t_star_end=100
