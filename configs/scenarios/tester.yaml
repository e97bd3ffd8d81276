description: >-
  The course's tester sweep: ten 9 s sine / square segments of decreasing amplitude and growing
  period, started with the ball at the servo end, x0 = [-0.19, 0, 0, 0] (ideal plant).
tags: [course]
order: 30
seeds: [0]
reference: tester
x0: [-0.19, 0.0, 0.0, 0.0]
duration: 90
plant: ideal
