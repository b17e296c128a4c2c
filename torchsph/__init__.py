"""torchsph: weakly-compressible SPH in PyTorch, fast on one GPU and correct on a CPU.

Modules, one per concept:
  kernels      smoothing kernels (cubic_spline, wendland_c2, quintic_spline), value and gradient
  neighbors    cell-list neighbour search (allocate / update, overflow as a value)
  eos          equations of state (tait, polynomial, ideal_gas)
  terms        physics terms: pure functions of state and neighbours returning rates
  walls        dummy-particle walls (Adami et al. 2012)
  integrators  tvd_rk3 (Shu-Osher), symplectic (position Verlet), euler; the stage update and EOS closure
  state        particle state, rates, the loop's device scalars (Carry)
  errors       every error class; the error flags of the loop
  config       typed configs (Hydra structured configs) and the checks of their settings
  scenes       scene declarations: geometry, materials, the terms used
  configure    the whole config with the scenes: Hydra registration, validation
  solver       right-hand side, time-step control, the step on the device, health checks
  execution    resolution of the auto execution modes; torch settings; profiler labels
  graphs       CUDA-graph execution of the step on static buffers
  runner       the host loop: chunks of steps, regrowth and redo, blow-up reports
  checkpoint   checkpoint files: the loop state at a frame, for bit-for-bit restarts
  io           HDF5 trajectory (LagrangeBench layout), XDMF, CSV
  app          one run from a config: build, loop over frames, write the outputs
"""

__version__ = "0.1.0"
