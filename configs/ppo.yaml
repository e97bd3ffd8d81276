# PPO on BallBeam-v0, keyed like rl-baselines3-zoo's hyperparameter files (no eval: mappings and names).
# The shipped baseline pretrained/ppo was trained with exactly this file (see docs/benchmark.md).
BallBeam-v0:
  n_timesteps: 1.0e6
  policy: MlpPolicy
  n_envs: 4
  normalize: {norm_obs: true, norm_reward: false}
  policy_kwargs:
    net_arch: {pi: [64, 64], vf: [64, 64]}
    activation_fn: tanh
    log_std_init: -1.0
  # Training episodes: 20 s of the course's random generator (fresh trajectories every episode),
  # the EKF observation with a 2 s preview; the termination penalty is in the env's reward units.
  env_kwargs:
    duration: 20
    termination_penalty: 1.0
  learning_rate: 3.0e-4
  n_steps: 1024
  batch_size: 256
  n_epochs: 10
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  ballbeam:
    # x2000 = steps per 20 s episode: the per-step reward becomes the score's cost rate
    # -(1800 e^2 + 5 u^2), and the termination penalty 1.0 becomes -2000.
    reward_scale: 2000
    start: {course: 0.5, tester: 0.1, z: 0.18, dz: 0.2, theta: 0.96, dtheta: 2.0}
    features: {preview_stride: 2, relative: true}
    eval: {freq: 100000, episodes: 5, seed: 9000, duration: 90}
    checkpoint_freq: 50000
