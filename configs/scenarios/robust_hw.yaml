description: >-
  Held-out randomised hardware-like plants: 20 s course random references; at every run the
  servo gain K and time constant tau are drawn within +-20 % of nominal and both friction
  coefficients within +-50 % (mu_s = 0.15, mu_r = 0.1 nominal), with 2-6 mm ball-sensor noise,
  the 4096-count encoder and one step of input delay. The agents get the nominal parameters only.
  Seeds 5000-5002 serve nothing else (no tuning, training or validation).
tags: [robust]
order: 160
seeds: [5000, 5001, 5002]
reference: random
x0: [0.0, 0.0, -55 deg, 0.0]
duration: 20
plant: friction
plant_params: {mu_s: 0.15, mu_r: 0.10}
hardware: {z_std: 0.002, z_std_servo_end: 0.004, encoder_counts: 4096, input_delay_steps: 1}
randomize: {K_rel: 0.2, tau_rel: 0.2, mu_s_rel: 0.5, mu_r_rel: 0.5}
