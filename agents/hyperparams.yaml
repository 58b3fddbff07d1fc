# Per-algorithm hyperparameters, keyed by env id and then scenario (RL Baselines3 Zoo style).
# "default" applies to any scenario without its own entry; a scenario entry overrides it.
# Keys other than policy_kwargs/normalize/n_envs are passed to the SB3 algorithm.
sc3env/MultiLoop-v0:
  ppo:
    default:
      n_envs: 8
      normalize: {norm_obs: true, norm_reward: true, clip_obs: 10.0}
      policy: MlpPolicy
      n_steps: 256
      batch_size: 256
      n_epochs: 10
      learning_rate: 3.0e-4
      gamma: 0.9
      gae_lambda: 0.9
      clip_range: 0.2
      ent_coef: 0.0
      vf_coef: 0.5
      max_grad_norm: 0.5
      policy_kwargs: {net_arch: {pi: [128, 128], vf: [128, 128]}, log_std_init: -1.0}
  sac:
    default:
      n_envs: 4
      normalize: {norm_obs: true, norm_reward: false, clip_obs: 10.0}
      policy: MlpPolicy
      learning_rate: 3.0e-4
      buffer_size: 200000
      learning_starts: 2000
      batch_size: 256
      tau: 0.01
      gamma: 0.9
      train_freq: 1
      gradient_steps: 1
      ent_coef: auto
      policy_kwargs: {net_arch: [256, 256]}
  td3:
    default:
      n_envs: 4
      normalize: {norm_obs: true, norm_reward: false, clip_obs: 10.0}
      policy: MlpPolicy
      learning_rate: 1.0e-3
      buffer_size: 200000
      learning_starts: 2000
      batch_size: 256
      gamma: 0.9
      policy_kwargs: {net_arch: [256, 256]}
  a2c:
    default:
      n_envs: 8
      normalize: {norm_obs: true, norm_reward: true, clip_obs: 10.0}
      policy: MlpPolicy
      n_steps: 16
      learning_rate: 7.0e-4
      gamma: 0.9
      gae_lambda: 0.9
      policy_kwargs: {net_arch: [128, 128]}
