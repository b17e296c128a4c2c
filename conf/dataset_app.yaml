# torchsph dataset app (python -m torchsph.dataset): the main config's groups plus a dataset recipe.
# Every key is typed (torchsph/config.py, torchsph/dataset/config.py); unknown keys are errors.
defaults:
  - base_dataset_app
  - solver: default   # before scene: a scene config may override it (scene/dam_break.yaml)
  - scene: dam_break
  - output: default
  - run: default
  - dataset: dam_break_2d
  - override hydra/job_logging: none   # no <job>.log file
  - _self_

device: cpu      # cpu | cuda
dtype: float32   # float32 | float64
seed: 0          # (the trajectories' seeds are dataset.seed + slot, see torchsph/dataset/config.py)

output:
  dir: datasets_out   # the dataset folder is made inside it
  plots: false

# Hydra writes nothing of its own in a single run (the dataset folder records the resolved
# config in dataset.json and metadata.json); a multirun keeps its multirun.yaml and job folders
# under output.dir/.multirun.
hydra:
  run:
    dir: .
  sweep:
    dir: ${output.dir}/.multirun
    subdir: ${hydra.job.num}
  output_subdir: null
  job:
    chdir: false
