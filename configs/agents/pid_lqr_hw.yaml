agent: pid_lqr
description: >-
  The report's PID-wrapped LQR with its hardware gains (Table IV) and the voltage ramp of eq. (19),
  V_sat = min(0.5 + 10 t, 3) V.
params:
  kp1: 1.0
  ki1: 0.2
  kd1: 0.1
  kp2: 3.0
  ki2: 1.0
  kp3: 1.0
  Q: [1000.0, 100.0]
  R: 81.0
  v_sat_initial: 0.5
  v_sat_rate: 10.0
  v_sat_max: 3.0
safety: {start_speed: 0.02, start_rate: 0.2, rest_estimate: true}  # the rig's start, released at rest; a ball held at rest (agents.md)
