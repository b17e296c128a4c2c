# python -m torchsph.surrogate.rollout ckpt=RUN/last.ckpt dataset=DIR split=test rollout.steps=20 output.dir=ROLL
defaults:
  - surrogate_rollout_schema
  - _self_
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none

ckpt: ???
dataset: ???
split: test
output:
  dir: outputs/surrogate_rollout/${now:%Y-%m-%d_%H-%M-%S}  # the output folder

hydra:
  run:
    dir: ${output.dir}
  output_subdir: null
  job:
    chdir: false
