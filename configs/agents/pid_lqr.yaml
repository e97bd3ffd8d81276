agent: pid_lqr
description: >-
  The report's PID-wrapped LQR (eq. 12) with its simulation gains (Table II): kp1 1.2, kp2 3.0,
  kp3 1.0, other PID gains 0, LQR Q = diag(1000, 100), R = 1 on the servo subsystem.
params:
  kp1: 1.2
  kp2: 3.0
  kp3: 1.0
  Q: [1000.0, 100.0]
  R: 1.0
safety: {}
