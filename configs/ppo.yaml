# PPO on BallBeam-v0, keyed like rl-baselines3-zoo's hyperparameter files (nothing is eval'd:
# policy_kwargs is a mapping, activation_fn a name). Train with the native vector env:
#   python train.py --algo ppo --config configs/ppo.yaml --seed 0 --out runs/ppo-0 --vec native
# docs/benchmark.md ("Learned agents") has the budget, the wall time and the scores.
BallBeam-v0:
  n_timesteps: 5.0e6    # about 10 minutes on 2 cores with the native vector env
  policy: MlpPolicy
  n_envs: 64
  normalize: {norm_obs: true, norm_reward: true}
  policy_kwargs:
    net_arch: {pi: [64, 64], vf: [64, 64]}
    activation_fn: tanh
    log_std_init: -1.5
  # Training episodes: 30 s of the course's random generator (a fresh trajectory every episode),
  # the EKF observation with the default 2 s / 40-point preview. An early stop costs the env's
  # default 100 score points: it must cost more than any run that survives.
  env_kwargs:
    duration: 30
    termination_penalty: 100.0
  learning_rate: 3.0e-4
  n_steps: 256          # x 64 envs = 16384 samples per update
  batch_size: 1024
  n_epochs: 5
  gamma: 0.995
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  ballbeam:
    # x3000 = steps per 30 s episode: the per-step reward becomes the score's cost rate
    # -(1800 e^2 + 5 u^2); VecNormalize then scales it for the critic.
    reward_scale: 3000
    # half of the episodes start at the course's start (servo at its lower stop), 10% at the
    # tester's, the rest near the origin
    start: {course: 0.5, tester: 0.1, z: 0.05, dz: 0.05, theta: 0.1, dtheta: 0.2}
    features: {preview_stride: 2, relative: true}
    eval: {freq: 100000, episodes: 5, seed: 9000, duration: 90}
    checkpoint_freq: 100000
