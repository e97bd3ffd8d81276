# PPO search space for `python train.py optimize --algo ppo` (ballbeam_train.study).
# Every value goes through the config's own checks; dotted names are nested config keys.
# Ranges in the spirit of rl-baselines3-zoo's PPO sampler, narrowed around configs/ppo.yaml.
base: ../ppo.yaml
sampler: {n_startup_trials: 5}
# a trial stops when its validation score is worse than the median of the earlier trials' at
# the same timestep (after 2 finished trials; the validations are ppo.yaml's ballbeam.eval)
pruner: {type: median, n_startup_trials: 2, n_warmup_steps: 0}
params:
  learning_rate: {type: float, low: 3.0e-5, high: 1.0e-3, log: true}
  n_steps: {type: categorical, choices: [64, 128, 256]}
  batch_size: {type: categorical, choices: [256, 512, 1024]}
  n_epochs: {type: int, low: 3, high: 20}
  gamma: {type: categorical, choices: [0.99, 0.995, 0.998]}
  gae_lambda: {type: categorical, choices: [0.9, 0.95, 0.98]}
  clip_range: {type: categorical, choices: [0.1, 0.2, 0.3]}
  ent_coef: {type: float, low: 1.0e-8, high: 1.0e-2, log: true}
  max_grad_norm: {type: categorical, choices: [0.3, 0.5, 1.0, 2.0]}
  policy_kwargs.log_std_init: {type: float, low: -2.0, high: 0.0}
