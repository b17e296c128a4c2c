defaults:
  - base_output
  - _self_
dir: null   # null: Hydra's run folder (outputs/DATE/TIME)
