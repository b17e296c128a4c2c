"""torchsph: weakly-compressible SPH in PyTorch, fast on one GPU and correct on a CPU.

Modules, one per concept:
  kernels      smoothing kernels (cubic_spline, wendland_c2), value and gradient
  neighbors    cell-list neighbour search (allocate / update, overflow as a value)
  eos          equations of state (tait, polynomial, ideal_gas)
  terms        physics terms: pure functions of state and neighbours returning rates
  walls        dummy-particle walls (Adami et al. 2012)
  integrators  tvd_rk3 (Shu-Osher), euler
  scenes       scene declarations: geometry, materials, the terms used
  io           HDF5 trajectory (LagrangeBench layout), XDMF, CSV
  runner       the time-step loop on the device
"""

__version__ = "0.1.0"
