# Residual PPO on preview_vc_hw on mixed hardware: configs/ppo_residual_vc_hw.yaml (the fitted _hw
# plant, K and tau +-15 %, friction +-40 %, the same policy, budget and hyperparameters) with
# its 64 training envs on four sensor settings (ballbeam.hardware_mix, at the end), so that
# training sees input delay and noise levels other than the fitted ones, all milder than the
# held-out robust group's. Validation (model selection) stays on the fitted sensors, seeds 9000-9002.
# Train with the native vector env:
#   python train.py --algo ppo --config configs/ppo_residual_vc_mix_hw.yaml --seed 0 --out runs/ppo-residual-vc-mix-hw-0 --vec native
# docs/benchmark.md ("Hardware-like learned agents") has the budget, the wall time and the scores.
BallBeam-v0:
  n_timesteps: 1.5e5
  policy: MlpPolicy
  n_envs: 64
  normalize: {norm_obs: true, norm_reward: false}
  policy_kwargs:
    net_arch: {pi: [64, 64], vf: [128, 128]}
    activation_fn: tanh
    log_std_init: -2.5    # in units of the residual's 0.5 V: 0.04 V of exploration noise
  # Training episodes: 30 s of the course's random generator on the fitted plant; an early stop
  # costs 10 score points. Validation (model selection): 3 x 90 s on seeds 9000-9002 of the same
  # randomised plant; never the evaluation seeds (1000-1002, 0-2) nor robust's (7000-7099).
  env_kwargs:
    duration: 30
    termination_penalty: 10.0
    plant: friction
    plant_params: {mu_s: 0.0708, mu_r: 0.0755, u_deadzone: 0.453, theta_offset: -0.0397}
    hardware: {z_std: 0.00267, z_std_servo_end: 0.0033, encoder_counts: 4096, input_delay_steps: 0}
    ekf: {R_model: sigmoid}
    randomize: {K_rel: 0.15, tau_rel: 0.15, mu_s_rel: 0.4, mu_r_rel: 0.4, K_scale: 1.3, tau_scale: 0.536}
  learning_rate: 3.0e-5
  n_steps: 128          # x 64 envs = 8192 samples per update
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
    residual: {agent: preview_vc_hw, scale: 0.5}
    # the per-step reward becomes 1/100 of the score's cost rate, -(18 e^2 + 0.05 u^2); not
    # normalised (norm_reward: false), as for configs/ppo.yaml
    reward_scale: 30
    # mostly the course's start (servo at its lower stop), the rest near the origin
    start: {course: 0.7, tester: 0.0, z: 0.05, dz: 0.05, theta: 0.1, dtheta: 0.2}
    features: {preview_stride: 2, relative: true}
    eval: {freq: 50000, episodes: 3, seed: 9000, duration: 90}
    checkpoint_freq: 100000
    # the 64 envs in four groups of 16 on four sensor settings, every one milder than robust_hw's
    # (4 + 5 mm ball noise, 1 mrad servo-angle noise, one step of delay): the fitted sensors, the
    # same with a step of input delay, and both with 25 % more ball noise and 0.5 mrad angle noise
    hardware_mix:
      - {}
      - {input_delay_steps: 1}
      - {z_std: 0.0033, z_std_servo_end: 0.004, theta_std: 0.0005}
      - {z_std: 0.0033, z_std_servo_end: 0.004, theta_std: 0.0005, input_delay_steps: 1}
