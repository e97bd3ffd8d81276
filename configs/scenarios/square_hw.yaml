description: 'Hardware-like square wave, 90 s from the servo''s lower stop, ball released 5 cm uphill;
  friction mu_s = 0.0708, mu_r = 0.0755 (eqs. 17-18), a 0.453 V servo deadzone, the true servo K x 1.3
  and tau x 0.536 (the EKF and agents keep the model''s), the beam level at 2.3 deg, 2.7 mm ball-sensor
  noise rising to 6 mm at the servo end, the 4096-count encoder and 0 step(s) of input delay: the plant
  fitted to the report''s Table V (ballbeam_eval.identify, docs/benchmark.md).'
tags: [hardware]
order: 120
seeds: [0, 1, 2]
reference: {kind: square, amplitude: 0.05, period: 8.0}
x0: [0.05, 0.0, -55 deg, 0.0]
duration: 90
plant: friction
plant_params: {mu_s: 0.0708, mu_r: 0.0755, u_deadzone: 0.453, theta_offset: -0.0397}
hardware: {z_std: 0.00267, z_std_servo_end: 0.0033, encoder_counts: 4096, input_delay_steps: 0}
ekf: {R_model: sigmoid}
randomize: {K_scale: 1.3, tau_scale: 0.536}
