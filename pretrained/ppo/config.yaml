# resolved config of this run (ppo, seed 0); the command is in run.json
BallBeam-v0:
  n_timesteps: 2000000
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
      - 64
      - 64
    activation_fn: tanh
    log_std_init: -1.0
  env_kwargs:
    duration: 30
    termination_penalty: 10.0
  learning_rate: 0.0003
  n_steps: 128
  batch_size: 512
  n_epochs: 10
  gamma: 0.995
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  ballbeam:
    reward_scale: 30.0
    start:
      course: 0.5
      tester: 0.1
      z: 0.05
      dz: 0.05
      theta: 0.1
      dtheta: 0.2
    features:
      preview_stride: 2
      relative: true
      velocity_error: true
      action_scale: 2.0
    residual: null
    eval:
      freq: 100000
      episodes: 5
      seed: 9000
      duration: 90.0
    checkpoint_freq: 100000
