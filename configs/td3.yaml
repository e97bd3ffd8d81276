# TD3 on BallBeam-v0, keyed like rl-baselines3-zoo's hyperparameter files (no eval: mappings and names).
# Not tuned: a starting point; see docs/benchmark.md for what has been measured.
BallBeam-v0:
  n_timesteps: 3.0e5
  policy: MlpPolicy
  n_envs: 2
  normalize: {norm_obs: true, norm_reward: true}
  policy_kwargs:
    net_arch: {pi: [256, 256], qf: [256, 256]}
    activation_fn: relu
  env_kwargs:
    duration: 30
    termination_penalty: 100.0  # an early stop must cost more than any surviving run
  noise_type: normal
  noise_std: 0.1
  learning_rate: 1.0e-3
  buffer_size: 300000
  learning_starts: 10000
  batch_size: 256
  tau: 0.005
  gamma: 0.99
  train_freq: 8
  gradient_steps: 8
  policy_delay: 2
  target_policy_noise: 0.2
  target_noise_clip: 0.5
  ballbeam:
    reward_scale: 3000  # steps per 30 s episode: rewards become the score's cost rate
    start: {course: 0.5, tester: 0.1, z: 0.05, dz: 0.05, theta: 0.1, dtheta: 0.2}
    features: {preview_stride: 2, relative: true}
    eval: {freq: 50000, episodes: 5, seed: 9000, duration: 90}
    checkpoint_freq: 25000
