# python -m torchsph.surrogate.train dataset=DIR model=gns_10_128 ... (typed in torchsph/surrogate/config.py)
defaults:
  - surrogate_train_schema
  - model: gns_10_128
  - _self_
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none

dataset: ???          # dataset folder in the LagrangeBench layout ({2D|3D}_{CASE}_..., train/valid/test.h5, metadata.json)
ckpt_path: null       # resume: a checkpoint path, or auto (output.dir/last.ckpt if it exists)
output:
  dir: outputs/surrogate_train/${now:%Y-%m-%d_%H-%M-%S}  # the run folder

hydra:
  run:
    dir: ${output.dir}
  output_subdir: null
  job:
    chdir: false
