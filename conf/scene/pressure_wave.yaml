# Issue 3: Gaussian energy deposition in a 10 cm x 10 cm mercury square, free surfaces all round.
defaults:
  - base_pressure_wave
  - _self_
dx: 0.0005          # m
t_end: 1.0e-4       # s
sigma: 0.004        # m
peak_pressure: 2.0e7  # Pa
pulse_length: 0.0   # s (0: instantaneous)
