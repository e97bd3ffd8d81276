description: >-
  Held-out randomised hardware-like plants, centred on the fitted _hw plant: 90 s course random
  references from x0 = [0.05, 0, -55 deg, 0]; at every run the true servo gain and time constant
  are drawn within +-20 % of the fitted ones (K x 1.3, tau x 0.536 of the model's, as in the _hw
  scenarios) and both friction coefficients within +-50 % of the fitted mu_s = 0.0708,
  mu_r = 0.0755 (all wider than any training randomisation); the fitted 0.453 V servo deadzone and
  2.3 deg beam offset; sensors unlike the training plants': 4 mm ball-sensor noise rising to 9 mm
  at the servo end, 1 mrad servo-angle noise before the 4096-count encoder, and one step of input
  delay (the fitted plant has none). The agents and the EKF get the nominal parameters only.
  Seeds 7000-7099 are reserved for this group: no tuning, training, validation or model selection
  uses them (training draws from seeds >= 1000000, validation 9000-9999, eval_random 1000-1002).
tags: [robust]
order: 160
seeds: [7000, 7001, 7002]
reference: random
x0: [0.05, 0.0, -55 deg, 0.0]
duration: 90
plant: friction
plant_params: {mu_s: 0.0708, mu_r: 0.0755, u_deadzone: 0.453, theta_offset: -0.0397}
hardware: {z_std: 0.004, z_std_servo_end: 0.005, theta_std: 0.001, encoder_counts: 4096, input_delay_steps: 1}
ekf: {R_model: sigmoid}
randomize: {K_rel: 0.2, tau_rel: 0.2, mu_s_rel: 0.5, mu_r_rel: 0.5, K_scale: 1.3, tau_scale: 0.536}
