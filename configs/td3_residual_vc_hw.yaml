# Residual TD3 on preview_vc_hw (hardware-like plant, domain randomisation): a bounded correction
# (+-0.5 V) on top of the velocity-corrected hardware LQ preview tracker (preset preview_vc_hw,
# no safety filter), whose voltage the policy also sees. The policy's last layer starts at zero
# (ballbeam.residual.zero_init), so the first policy is preview_vc_hw itself; the actor moves at
# one update in 8 (policy_delay), each training reward pays 0.01 a^2 for the correction
# (ballbeam.residual.penalty; the rewards are about -0.03 per step). The plant is
# configs/ppo_residual_hw.yaml's (the fitted _hw plant, K and tau +-15 %, friction +-40 %).
# NOT a working recipe: the last of the TD3 variants in docs/benchmark.md ("Hardware-like learned
# agents"), all of which got worse than preview_vc_hw on validation as they trained. Train with:
#   python train.py --algo td3 --config configs/td3_residual_vc_hw.yaml --seed 0 --out runs/td3-residual-vc-hw-0 --vec native
BallBeam-v0:
  n_timesteps: 3.0e5
  policy: MlpPolicy
  n_envs: 64
  normalize: {norm_obs: true, norm_reward: false}
  policy_kwargs:
    net_arch: {pi: [64, 64], qf: [128, 128]}
    activation_fn: relu
  env_kwargs:
    duration: 30
    termination_penalty: 10.0
    plant: friction
    plant_params: {mu_s: 0.0708, mu_r: 0.0755, u_deadzone: 0.453, theta_offset: -0.0397}
    hardware: {z_std: 0.00267, z_std_servo_end: 0.0033, encoder_counts: 4096, input_delay_steps: 0}
    ekf: {R_model: sigmoid}
    randomize: {K_rel: 0.15, tau_rel: 0.15, mu_s_rel: 0.4, mu_r_rel: 0.4, K_scale: 1.3, tau_scale: 0.536}
  noise_type: normal
  noise_std: 0.2            # in units of the residual's 0.5 V: 0.1 V
  learning_rate: 3.0e-5
  buffer_size: 300000
  learning_starts: 10000
  batch_size: 512
  tau: 0.005
  gamma: 0.98
  train_freq: 1             # every vector step (64 transitions) ...
  gradient_steps: 8         # ... 8 updates
  policy_delay: 8
  target_policy_noise: 0.2  # 0.1 V
  target_noise_clip: 0.5
  ballbeam:
    residual: {agent: preview_vc_hw, scale: 0.5, zero_init: true, penalty: 0.01}
    reward_scale: 30
    start: {course: 0.7, tester: 0.0, z: 0.05, dz: 0.05, theta: 0.1, dtheta: 0.2}
    features: {preview_stride: 2, relative: true}
    eval: {freq: 50000, episodes: 3, seed: 9000, duration: 90}
    checkpoint_freq: 100000
