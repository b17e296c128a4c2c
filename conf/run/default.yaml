defaults:
  - base_run
  - _self_
