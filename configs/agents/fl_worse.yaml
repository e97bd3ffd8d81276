agent: fl
description: >-
  Approximate feedback linearisation, the worse approximation (centripetal term dropped; the
  report's L_f^4 h), with the report's simulation poles (Table II).
params:
  approximation: worse
  poles: [-1.12, -2.7, -6.0, -32.5]
safety: {}
