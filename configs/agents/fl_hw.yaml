agent: fl
description: >-
  The report's hardware FL (Section V): friction-aware model (eqs. 17-18, mu_s 0.15, mu_r 0.1),
  hardware poles (Table IV) {-1.5, -2.7, -6.0, -32.5} and the voltage ramp of eq. (19),
  V_sat = min(0.5 + 2.5 t, 3) V. Meant for plant="friction".
params:
  approximation: better
  poles: [-1.5, -2.7, -6.0, -32.5]
  friction: true
  mu_s: 0.15
  mu_r: 0.10
  v_sat_initial: 0.5
  v_sat_rate: 2.5
  v_sat_max: 3.0
safety: {start_speed: 0.02, start_rate: 0.2, rest_estimate: true}  # the rig's start, released at rest; a ball held at rest (agents.md)
