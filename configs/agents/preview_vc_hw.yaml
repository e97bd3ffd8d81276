agent: preview_vc
description: >-
  preview_hw (LQ preview tracker with the rig's one-step input delay, friction offset, nominal beam
  offset and deadzone inverted) on a bias-corrected ball velocity (the EKF's velocity, biased by the
  offset and friction its model lacks, minus its low-passed difference from the position estimate's
  slope, 3 s), its feedforward on the reference 0.15 s ahead, and no voltage where the tracker asks
  for less than 0.3 V. Nominal parameters only. Tuned on sine_hw / square_hw seed 9000 and
  eval_random_hw seeds 9000-9002 (30 s runs), never on the evaluation seeds or robust_hw.
params: {}
safety: {start_speed: 0.02, start_rate: 0.2, rest_estimate: true}  # the rig's start, released at rest; a ball held at rest (agents.md)
