# PPO on BallBeam-v0, keyed like rl-baselines3-zoo's hyperparameter files (nothing is eval'd:
# policy_kwargs is a mapping, activation_fn a name). Train with the native vector env:
#   python train.py --algo ppo --config configs/ppo.yaml --seed 0 --out runs/ppo-0 --vec native
# docs/benchmark.md ("Learned agents") has the budget, the wall time and the scores.
BallBeam-v0:
  n_timesteps: 2.0e6    # about 7 minutes on 2 cores with the native vector env
  policy: MlpPolicy
  n_envs: 64
  # Observations normalised; rewards NOT: VecNormalize's return statistics were dominated for
  # the whole run by the early stops (return std about 6800 against per-step costs of about 1),
  # which left the tracking cost at 1e-3 of the critic's scale. A fixed scale instead (below).
  normalize: {norm_obs: true, norm_reward: false}
  policy_kwargs:
    net_arch: {pi: [64, 64], vf: [64, 64]}
    activation_fn: tanh
    log_std_init: -1.0  # in units of action_scale (2 V): about 0.74 V of exploration noise
  # Training episodes: 30 s of the course's random generator (a fresh trajectory every episode),
  # the EKF observation with the default 2 s / 40-point preview. An early stop costs 10 score
  # points (x 30 = 300 reward units, against about 0.1 per step of tracking cost).
  env_kwargs:
    duration: 30
    termination_penalty: 10.0
  learning_rate: 3.0e-4
  n_steps: 128          # x 64 envs = 8192 samples per update
  batch_size: 512
  n_epochs: 10
  gamma: 0.995
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  ballbeam:
    # the per-step reward becomes 1/100 of the score's cost rate, -(18 e^2 + 0.05 u^2)
    reward_scale: 30
    # half of the episodes start at the course's start (servo at its lower stop), 10% at the
    # tester's, the rest near the origin
    start: {course: 0.5, tester: 0.1, z: 0.05, dz: 0.05, theta: 0.1, dtheta: 0.2}
    # tracking errors (z_hat - z_ref, dz_hat - dz_ref), preview relative to z_ref(t);
    # one unit of action is 2 V (the whole +-10 V range stays reachable)
    features: {preview_stride: 2, relative: true, velocity_error: true, action_scale: 2.0}
    eval: {freq: 100000, episodes: 5, seed: 9000, duration: 90}
    checkpoint_freq: 100000
