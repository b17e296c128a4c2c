defaults:
  - base_solver
  - _self_
# see torchsph/config.py SolverConfig for every key
kernel: wendland_c2
integrator: tvd_rk3
neighbors: auto
