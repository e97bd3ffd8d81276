# resolved config of this run (ars, seed 0); the command is in run.json
BallBeam-v0:
  policy: MlpPolicy
  normalize:
    norm_obs: true
    norm_reward: false
  env_kwargs:
    duration: 90
    x0:
    - 0.05
    - 0.0
    - -0.9599310885968813
    - 0.0
    plant: friction
    plant_params:
      mu_s: 0.0708
      mu_r: 0.0755
      u_deadzone: 0.453
      theta_offset: -0.0397
    hardware:
      z_std: 0.00267
      z_std_servo_end: 0.0033
      encoder_counts: 4096
      input_delay_steps: 0
    ekf:
      R_model: sigmoid
    randomize:
      K_rel: 0.15
      tau_rel: 0.15
      mu_s_rel: 0.4
      mu_r_rel: 0.4
      K_scale: 1.3
      tau_scale: 0.536
  ballbeam:
    reward_scale: 1.0
    features:
      preview_stride: 2
      relative: true
      history:
        signals:
        - z
        - dz
        - dtheta
        - u_prev
        - u_agent
        lags:
        - 2
        - 10
        - 30
        lowpass:
        - 5
        - 25
    residual:
      agent: preview_vc_hw
      scale: 1.0
      acts_on: command
    eval:
      freq: 100000
      episodes: 3
      seed: 9000
      duration: 90.0
    checkpoint_freq: 50000
  ars:
    iterations: 30
    directions: 8
    top: 4
    step_size: 0.005
    noise: 0.02
    episodes: 1
    eval_every: 5
    stop_penalty: 10.0
    hardware:
    - z_std: 0.00267
      z_std_servo_end: 0.0033
      encoder_counts: 4096
      input_delay_steps: 0
    - z_std: 0.0033
      z_std_servo_end: 0.004
      theta_std: 0.0005
      encoder_counts: 4096
      input_delay_steps: 1
