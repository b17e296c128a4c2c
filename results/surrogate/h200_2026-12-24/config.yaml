dataset: /tmp/w/ds/full/dam_break_2d/20261224_142045/2D_DAM_5570_401f_dam_break_2d
model:
  name: gns
  num_mp_steps: 10
  latent_size: 128
  num_mlp_layers: 2
  embedding_size: 16
  input_seq_length: 6
  aggregate: delta
train:
  batch_size: 1
  noise_std: null
  pushforward_steps:
  - -1
  - 20000
  - 300000
  - 400000
  pushforward_unrolls:
  - 0
  - 1
  - 2
  - 3
  pushforward_probs:
  - 18.0
  - 2.0
  - 1.0
  - 1.0
  pushforward_start: clean
  pushforward_kinematic: model
  num_workers: 0
  windows_on_device: true
  cuda_graph: false
  seed: 0
optim:
  lr: 0.0005
  lr_final: 1.0e-06
  lr_decay_rate: 0.1
  lr_decay_steps: 100000.0
  weight_decay: 1.0e-08
  fused: auto
trainer:
  max_steps: 500000
  max_time: 225s
  accelerator: gpu
  devices: 1
  precision: 32-true
  val_check_interval: 2000
  checkpoint_every_n_steps: 1000
  log_every_n_steps: 100
  compile: auto
  matmul_precision: high
  progress: false
eval:
  rollout_steps: 20
  num_windows: 50
graph:
  backend: auto
  safety: 2.0
  layout: compact
  edge_safety: 1.25
output:
  dir: /tmp/w/run
ckpt_path: auto
traceback: false
