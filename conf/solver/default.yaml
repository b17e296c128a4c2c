defaults:
  - base_solver
  - _self_
# see torchsph/config.py SolverConfig for every key
kernel: wendland_c2
# smoothing length h = h_over_dx dx: the scene's own h_over_dx where its config declares one
# (examples/elliptical_drop.py: 2), else 1.3 (torchsph.scenes.smoothing_ratio); solver.h_over_dx=X wins
h_over_dx: ${torchsph_h_over_dx:${scene.name}}
integrator: tvd_rk3
neighbors: auto
