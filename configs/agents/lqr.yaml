agent: lqr
description: >-
  Discrete LQR on the model linearised at the origin with the score's own weights (1800 on the
  squared position error, 5 on the squared voltage) and reference feedforward through the servo.
params:
  feedforward: true
safety: {}
