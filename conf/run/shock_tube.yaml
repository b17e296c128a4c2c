# run settings for the Sod shock tube: density bounds wide enough for the 8:1 density ratio
# (conf/scene/shock_tube.yaml selects this config, so scene=shock_tube alone runs)
defaults:
  - base_run
  - _self_
density_bounds: [0.05, 20.0]
