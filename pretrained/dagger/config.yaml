# resolved config of this run (dagger, seed 2); the command is in run.json
BallBeam-v0:
  n_timesteps: 400000
  policy: MlpPolicy
  n_envs: 32
  normalize:
    norm_obs: true
    norm_reward: false
  policy_kwargs:
    net_arch:
      pi:
      - 128
      - 128
      vf:
      - 64
      - 64
    activation_fn: tanh
    log_std_init: -1.0
  env_kwargs:
    duration: 30
  ballbeam:
    reward_scale: 1.0
    start:
      course: 0.5
      tester: 0.1
      z: 0.05
      dz: 0.05
      theta: 0.1
      dtheta: 0.2
    features:
      preview_stride: 1
      relative: true
      velocity_error: true
      action_scale: 2.0
    residual: null
    eval:
      freq: 100000
      episodes: 5
      seed: 9000
      duration: 90.0
    checkpoint_freq: 50000
  imitation:
    expert: preview_lqr
    iterations: 8
    beta0: 1.0
    beta_decay: 0.5
    action_noise: 0.3
    gradient_steps: 3000
    batch_size: 512
    learning_rate: 0.001
    final_learning_rate: 5.0e-05
    max_samples: 2000000
