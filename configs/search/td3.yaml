# TD3 search space for `python train.py optimize --algo td3` (ballbeam_train.study).
base: ../td3.yaml
sampler: {n_startup_trials: 5}
pruner: {type: median, n_startup_trials: 2, n_warmup_steps: 0}
params:
  learning_rate: {type: float, low: 3.0e-5, high: 3.0e-3, log: true}
  batch_size: {type: categorical, choices: [64, 128, 256, 512]}
  tau: {type: categorical, choices: [0.005, 0.01, 0.02, 0.05]}
  gamma: {type: categorical, choices: [0.98, 0.99, 0.995]}
  train_freq: {type: categorical, choices: [1, 4, 8, 16]}
  noise_std: {type: float, low: 0.05, high: 0.5}
