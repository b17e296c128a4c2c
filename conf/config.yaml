# torchsph: the primary config. Every key is typed (torchsph/config.py); unknown keys are errors.
defaults:
  - base_config
  - run: default  # run and solver before scene: a scene config may override them (scene/shock_tube.yaml, scene/dam_break.yaml)
  - solver: default
  - scene: dam_break
  - output: default
  - override hydra/job_logging: stdout   # log lines on stdout, no <job>.log file: a run writes only its own files
  - _self_

device: cpu      # cpu | cuda
dtype: float32   # float32 | float64
seed: 0

# Output folders (torchsph/output_dir.py): with output.dir=OUT a run writes into OUT and Hydra
# makes no folder of its own; a sweep (-m) writes job k into OUT/k. Without output.dir: Hydra's
# outputs/DATE/TIME (multirun/DATE/TIME/k). The .hydra/ record is written by torchsph when the run
# starts (output_subdir null), so a refused run writes nothing.
hydra:
  run:
    dir: ${torchsph_run_dir:${output.dir},outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}}
  sweep:
    dir: ${torchsph_sweep_dir:${output.dir},multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}}
    subdir: ${hydra.job.num}
  output_subdir: null
  job:
    chdir: false
