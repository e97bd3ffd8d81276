description: >-
  The course's sine, z_ref = 0.075 sin(2 pi t / 8) m, for 90 s from the servo's lower stop
  (ideal plant, noise-free measurements, as in the course simulator).
tags: [course]
order: 10
seeds: [0]
reference: {kind: sine, amplitude: 0.075, period: 8.0}
x0: [0.0, 0.0, -55 deg, 0.0]
duration: 90
plant: ideal
