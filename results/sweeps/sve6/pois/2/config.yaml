scene:
  name: poiseuille
  resolution: 40
  t_end: 0.1
  d: 0.001
  nu: 1.0e-06
  F: 0.0002
  rho0: 1000.0
  mach: 0.01
  columns: 12
  no_slip: true
  frame_dt: 0.01
solver:
  kernel: wendland_c2
  h_over_dx: 1.3
  integrator: tvd_rk3
  cfl: 0.25
  force_cfl: 0.25
  viscous_cfl: 0.125
  dt: null
  neighbors: auto
  cell_hash: linear
  skin: 0.1
  rebuild_every: 1
  neighbor_safety: 1.5
  max_neighbors: null
  interactions: auto
  compile: auto
  compile_scope: rhs
  cuda_graphs: null
  graph_rebuild: true
output:
  dir: null
  frame_dt: null
  trajectory: false
  plots: false
  progress: false
run:
  checkpoint_every: null
  checkpoint_every_steps: null
  resume: false
  sync_every: 0
  max_steps: null
  density_bounds:
  - 0.5
  - 2.0
  traceback: false
device: cpu
dtype: float32
seed: 0
