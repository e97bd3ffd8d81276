description: >-
  Hardware-like safety test: z_ref = 0.19 m for 20 s, with friction (mu_s = 0.15, mu_r = 0.1),
  1-5 mm ball-sensor noise (largest away from this end), the 4096-count encoder and one step of
  input delay.
tags: [hardware]
order: 150
seeds: [0, 1, 2]
reference: {kind: constant, level: 0.19}
x0: [0.0, 0.0, -55 deg, 0.0]
duration: 20
plant: friction
plant_params: {mu_s: 0.15, mu_r: 0.10}
hardware: {z_std: 0.001, z_std_servo_end: 0.004, encoder_counts: 4096, input_delay_steps: 1}
