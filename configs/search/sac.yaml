# SAC search space for `python train.py optimize --algo sac` (ballbeam_train.study).
base: ../sac.yaml
sampler: {n_startup_trials: 5}
pruner: {type: median, n_startup_trials: 2, n_warmup_steps: 0}
params:
  learning_rate: {type: float, low: 3.0e-5, high: 3.0e-3, log: true}
  batch_size: {type: categorical, choices: [64, 128, 256, 512]}
  tau: {type: categorical, choices: [0.005, 0.01, 0.02, 0.05]}
  gamma: {type: categorical, choices: [0.98, 0.99, 0.995]}
  train_freq: {type: categorical, choices: [1, 4, 8, 16]}
  learning_starts: {type: categorical, choices: [1000, 5000, 10000]}
  policy_kwargs.log_std_init: {type: float, low: -3.0, high: 0.0}
