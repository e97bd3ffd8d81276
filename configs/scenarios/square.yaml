description: >-
  The course's square wave, z_ref = 0.05 sign(sin(2 pi t / 8)) m, for 90 s from the servo's lower
  stop (ideal plant, noise-free measurements).
tags: [course]
order: 20
seeds: [0]
reference: {kind: square, amplitude: 0.05, period: 8.0}
x0: [0.0, 0.0, -55 deg, 0.0]
duration: 90
plant: ideal
