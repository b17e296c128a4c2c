# Start-up plane Poiseuille flow (Morris et al. 1997): d = 1 mm, nu = 1e-6 m^2/s, F = 2e-4 m/s^2.
defaults:
  - base_poiseuille
  - _self_
resolution: 40
t_end: 0.1
