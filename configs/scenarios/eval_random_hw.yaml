description: >-
  Hardware-like evaluation trajectories: 20 s course random references (held-out seeds), with
  friction (mu_s = 0.15, mu_r = 0.1), 1-5 mm ball-sensor noise, the 4096-count encoder and one
  step of input delay.
tags: [hardware]
order: 140
seeds: [1000, 1001, 1002]
reference: random
x0: [0.0, 0.0, -55 deg, 0.0]
duration: 20
plant: friction
plant_params: {mu_s: 0.15, mu_r: 0.10}
hardware: {z_std: 0.001, z_std_servo_end: 0.004, encoder_counts: 4096, input_delay_steps: 1}
