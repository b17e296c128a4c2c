scene:
  name: pressure_wave
  dx: 0.00025
  t_end: 0.0001
  L: 0.1
  sigma: 0.004
  peak_pressure: 20000000.0
  peak_temperature_rise: null
  pulse_length: 0.0
  alpha: 0.02
  delta: 0.0
  tensile_correction: true
  tensile_epsilon: 0.2
  tensile_n: 4
  p_min: null
  frame_dt: 1.0e-05
  probe_every: 2
  material:
    name: mercury
    rho0: 13546.0
    C0: 0.0
    C1: 28480465000.0
    C2: 0.0
    C3: 0.0
    C4: 2.73476
    C5: 2.73476
    C6: 0.0
    cv: 121.806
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
device: cuda
dtype: float32
seed: 0
