# The solver of the 2D dam break: the defaults with the acoustic CFL number at 0.75. At 0.75
# tvd_rk3 holds every dam-break figure (front, wall arrival, P1 plateau) and the hydrostatic
# tank's probe error of CFL 0.25 with 2.9x fewer force evaluations per simulated second, 1.47x
# below the tank's blow-up at 1.1 (results/validation/time_to_solution.md). scene=dam_break selects
# it; solver.cfl=0.25 (or solver=default) gives the general default back.
defaults:
  - default
  - _self_
cfl: 0.75
