agent: preview_hw
description: >-
  LQ preview tracker for the hardware-like plant: designed with the rig's one-step input delay,
  an angle offset of the nominal rolling friction against the ball's intended direction, and
  integral action against static friction and parameter error. Nominal parameters only.
params: {}
safety: {}
