agent: preview_lqr
description: >-
  LQ preview tracker with integral action (weight 1e4 on the squared integral of the position
  error, clipped at 0.05 m s) against the offsets friction leaves: for the rig and the friction
  plant. Weight chosen on sine_hw and square_hw.
params:
  integral: 10000.0
  integral_limit: 0.05
safety: {start_speed: 0.02, start_rate: 0.2, rest_estimate: true}  # the rig's start, released at rest; a ball held at rest (agents.md)
