# resolved config of this run (ppo, seed 2); the command is in run.json
BallBeam-v0:
  n_timesteps: 150000
  policy: MlpPolicy
  n_envs: 64
  normalize:
    norm_obs: true
    norm_reward: false
  policy_kwargs:
    net_arch:
      pi:
      - 64
      - 64
      vf:
      - 128
      - 128
    activation_fn: tanh
    log_std_init: -2.5
  env_kwargs:
    duration: 30
    termination_penalty: 10.0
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
  learning_rate: 3.0e-05
  n_steps: 128
  batch_size: 1024
  n_epochs: 5
  gamma: 0.99
  gae_lambda: 0.9
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  target_kl: 0.01
  ballbeam:
    reward_scale: 30.0
    start:
      course: 0.7
      tester: 0.0
      z: 0.05
      dz: 0.05
      theta: 0.1
      dtheta: 0.2
    features:
      preview_stride: 2
      relative: true
    residual:
      agent: preview_hw
      scale: 0.5
    eval:
      freq: 50000
      episodes: 3
      seed: 9000
      duration: 90.0
    checkpoint_freq: 100000
