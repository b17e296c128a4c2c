# 2D Taylor-Green vortex, periodic box L = 1 m, U = 1 m/s, Re = 100 (decay exp(-8 pi^2 nu t / L^2)).
defaults:
  - base_taylor_green
  - _self_
resolution: 50
t_end: 1.0
