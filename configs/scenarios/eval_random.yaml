description: >-
  Course evaluation trajectories: 90 s of one-period sine (amplitude U[0, 15] cm) and square
  (U[0, 10] cm) segments with periods U[6, 10] s, drawn from the seed. The seeds are held out:
  train.py draws training references from seeds >= 10**6 and validates on seeds 9000 and up.
tags: [course]
order: 40
seeds: [1000, 1001, 1002]
reference: random
x0: [0.0, 0.0, -55 deg, 0.0]
duration: 90
plant: ideal
