# Augmented Random Search (ballbeam_train.ars) of a bounded linear correction (+-1 V) of the
# velocity-corrected hardware preview tracker's *command* (preset preview_vc_hw, no safety
# filter): the correction is added before preview_vc_hw's voltage stage (its 0.3 V band and the
# deadzone's inversion, ballbeam.residual.acts_on: command), so that it decides with the tracker
# whether a deadzone-crossing pulse is sent; the policy sees the command and features with memory
# (ballbeam.features.history). Iteration 0 is preview_vc_hw itself (the correction starts at 0).
# Training plants and validation as configs/ars_vc_hw.yaml: the plant fitted to the report's
# Table V (the _hw scenarios' friction, deadzone, beam offset, servo K x 1.3 and tau x 0.536),
# every episode's servo gain and time constant drawn within +-15 % and both friction
# coefficients within +-40 % (narrower than the held-out robust group's +-20 % / +-50 %), under
# two hardware configurations mixed in every iteration: the fitted sensors without input delay,
# and noisier sensors (3.3 mm ball noise, 0.5 mrad servo angle noise) with one step of input
# delay (robust's sensors are noisier still).
#   python train.py --algo ars --config configs/ars_vc_hist_hw.yaml --seed 0 --out runs/ars-vc-hist-hw-0
# docs/benchmark.md ("Random search on a command residual with history") has the budget, wall
# time and scores.
BallBeam-v0:
  policy: MlpPolicy
  normalize: {norm_obs: true, norm_reward: false}
  # Training episodes: the course's 90 s random references from the _hw scenarios' start (the
  # objective is the course score of the whole run, as the leaderboard ranks it).
  env_kwargs:
    duration: 90
    x0: [0.05, 0.0, -0.9599310885968813, 0.0]
    plant: friction
    plant_params: {mu_s: 0.0708, mu_r: 0.0755, u_deadzone: 0.453, theta_offset: -0.0397}
    hardware: {z_std: 0.00267, z_std_servo_end: 0.0033, encoder_counts: 4096, input_delay_steps: 0}
    ekf: {R_model: sigmoid}
    randomize: {K_rel: 0.15, tau_rel: 0.15, mu_s_rel: 0.4, mu_r_rel: 0.4, K_scale: 1.3, tau_scale: 0.536}
  ballbeam:
    # the correction enters preview_vc_hw's command, before its deadzone band and inversion
    residual: {agent: preview_vc_hw, scale: 1.0, acts_on: command}
    # features with memory: for the ball position, the ball and servo velocity estimates, the last
    # voltage sent and preview_vc_hw's command, their change over 2, 10 and 30 steps and their
    # difference from a low-pass of 5 and 25 steps (0.05 and 0.25 s)
    features:
      preview_stride: 2
      relative: true
      history: {signals: [z, dz, dtheta, u_prev, u_agent], lags: [2, 10, 30], lowpass: [5, 25]}
    # validation (model selection): 3 x 90 s on seeds 9000-9002 under each hardware configuration;
    # never the evaluation seeds (1000-1002, 0-2) nor robust's (7000-7099)
    eval: {episodes: 3, seed: 9000, duration: 90}
  ars:
    iterations: 30
    directions: 8
    top: 4
    step_size: 0.005
    noise: 0.02
    episodes: 1
    eval_every: 5
    stop_penalty: 10.0
    hardware:
      - {z_std: 0.00267, z_std_servo_end: 0.0033, encoder_counts: 4096, input_delay_steps: 0}
      - {z_std: 0.0033, z_std_servo_end: 0.004, theta_std: 0.0005, encoder_counts: 4096, input_delay_steps: 1}
