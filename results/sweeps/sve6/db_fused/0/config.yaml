scene:
  name: dam_break
  H_over_dx: 10.0
  t_end: 0.7
  H: 1.0
  column_length: 2.0
  tank_length: 5.366
  tank_height: 3.0
  rho0: 1000.0
  c0: 50.0
  gamma: 7.0
  g: 9.81
  alpha: 0.01
  delta: 0.1
  kernel_correction: true
  tension: false
  wall_layers: 3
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
