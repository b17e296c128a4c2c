scene:
  name: taylor_green
  resolution: 16
  t_end: 0.4
  L: 1.0
  U: 1.0
  Re: 100.0
  rho0: 1.0
  c0: 10.0
  gamma: 1.0
  p_background: 0.0
  delta: 0.0
  shifting: 1.0
  frame_dt: 0.05
solver:
  kernel: cubic_spline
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
