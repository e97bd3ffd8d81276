description: >-
  Hardware-like sine: 20 s as on the rig, with friction (eqs. 17-18, mu_s = 0.15, mu_r = 0.1),
  1 mm ball-sensor noise rising by 4 mm at the servo end, the 4096-count encoder and one step of
  input delay.
tags: [hardware]
order: 110
seeds: [0, 1, 2]
reference: {kind: sine, amplitude: 0.075, period: 8.0}
x0: [0.0, 0.0, -55 deg, 0.0]
duration: 20
plant: friction
plant_params: {mu_s: 0.15, mu_r: 0.10}
hardware: {z_std: 0.001, z_std_servo_end: 0.004, encoder_counts: 4096, input_delay_steps: 1}
