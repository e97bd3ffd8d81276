agent: fl
description: >-
  Approximate feedback linearisation (Hauser, Sastry and Kokotovic), the better approximation,
  with the report's simulation poles (Table II) {-1.12, -2.7, -6.0, -32.5}.
params:
  approximation: better
  poles: [-1.12, -2.7, -6.0, -32.5]
safety: {}
