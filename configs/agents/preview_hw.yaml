agent: preview_hw
description: >-
  LQ preview tracker for the hardware-like plant: designed with the rig's one-step input delay,
  the servo angle offset by 2.5 times the nominal rolling friction against the ball's intended
  direction, the nominal beam offset and servo deadzone inverted, no integral action (on the
  hardware-like scenarios it cost more than it gained). Nominal parameters only.
params: {}
safety: {start_speed: 0.02, start_rate: 0.2, rest_estimate: true}  # the rig's start, released at rest; a ball held at rest (agents.md)
