# torchsph: the primary config. Every key is typed (torchsph/config.py); unknown keys are errors.
defaults:
  - base_config
  - scene: dam_break
  - solver: default
  - output: default
  - run: default
  - _self_

device: cpu      # cpu | cuda
dtype: float32   # float32 | float64
seed: 0
