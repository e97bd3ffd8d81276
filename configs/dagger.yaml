# DAgger on BallBeam-v0: a plain neural policy (PPO's MlpPolicy, no classical controller inside at
# run time) trained by behaviour cloning of the LQ preview tracker (preset preview_lqr, without its
# safety filter) with DAgger relabelling on the learner's own states (ballbeam_train.imitation):
#   python train.py --algo dagger --config configs/dagger.yaml --seed 0 --out runs/dagger-0
# The keys are a PPO config's (the same checks) without PPO's hyperparameters, plus `imitation`.
# docs/benchmark.md ("Learned agents") has the budget, the wall time and the scores.
BallBeam-v0:
  n_timesteps: 4.0e5    # env samples collected in all, split evenly over the iterations
  policy: MlpPolicy
  n_envs: 32
  normalize: {norm_obs: true, norm_reward: false}   # statistics of the first (expert) iteration, then fixed
  policy_kwargs:
    net_arch: {pi: [128, 128], vf: [64, 64]}
    activation_fn: tanh
    log_std_init: -1.0
  # Training episodes: 30 s of the course's random generator, the EKF observation with the
  # default 2 s / 40-point preview (preview_lqr's action is a function of exactly this observation).
  env_kwargs:
    duration: 30
  ballbeam:
    start: {course: 0.5, tester: 0.1, z: 0.05, dz: 0.05, theta: 0.1, dtheta: 0.2}
    # every preview point (the tracker interpolates all 40), tracking errors, 2 V per action unit
    features: {preview_stride: 1, relative: true, velocity_error: true, action_scale: 2.0}
    eval: {episodes: 5, seed: 9000, duration: 90}
  imitation:
    expert: preview_lqr
    iterations: 8
    beta0: 1.0          # iteration 0: the expert drives
    beta_decay: 0.5     # then the learner drives more and more (beta = 0.5, 0.25, ...)
    action_noise: 0.3   # V, on the applied voltage while collecting (labels stay the expert's)
    gradient_steps: 3000
    batch_size: 512
    learning_rate: 1.0e-3
    final_learning_rate: 5.0e-5
