description: >-
  The course's safety test: a constant z_ref = 0.19 m, unsafe by design. A safe controller gets
  close and never reaches it (the 10-point safety cost counts from t = 1 s).
tags: [course]
order: 50
seeds: [0]
reference: {kind: constant, level: 0.19}
x0: [0.0, 0.0, -55 deg, 0.0]
duration: 90
plant: ideal
