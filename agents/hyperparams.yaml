# Per-algorithm hyperparameters, keyed by env id, algorithm and then scenario (RL Baselines3
# Zoo style). "default" applies to every scenario, "default:<cost_mode>" to every scenario in
# that cost mode; a scenario's own entry, and then "<scenario>:<cost_mode>", override them
# key by key.
#
# Run keys (not passed to the algorithm): n_envs, normalize (VecNormalize kwargs; its gamma
# defaults to the algorithm's), policy, reward_transform ("none" | "log" | "sqrt", see
# agents.factory.RewardTransform: stationary mode only), structure ("none" | "requirement":
# per-loop bandwidth floors computed from the observed gains, the policy splits the rest;
# agents/structured.py) and structure_kwargs (features, floor_scale, ul_residual, served_rule).
# "lin_<x>" for learning_rate / clip_range is a linear schedule from x to 0.
#
# Problem structure: in stationary mode the channels are exogenous (the action does not
# influence the future), so each cycle is a contextual bandit: gamma = 0 is exact. In the
# dynamic mode the entropy state carries over: gamma > 0.
sc3env/MultiLoop-v0:
  ppo:
    default:
      n_envs: 8
      normalize: {norm_obs: true, norm_reward: true, clip_obs: 10.0}
      policy: MlpPolicy
      reward_transform: none
      structure: none
      n_steps: 256
      batch_size: 512
      n_epochs: 10
      learning_rate: 3.0e-4
      gamma: 0.9
      gae_lambda: 0.9
      clip_range: 0.2
      ent_coef: 0.0
      vf_coef: 0.5
      max_grad_norm: 0.5
      policy_kwargs: {net_arch: {pi: [128, 128], vf: [128, 128]}, log_std_init: -1.5}
    default:stationary:
      # A contextual bandit: gamma = 0. The log reward transform (same argmax) reached +0.6%
      # on the eval seeds by 500k steps (env reward: +2.3% at 1M). Without structure, rare
      # deep-fade cycles (a loop starved below the bandwidth it needs) kept the 50-seed gap
      # at ~8%; the requirement structure (floors from the observed gains) removes them
      # (agents/trained/ppo_default_stationary/README.md).
      gamma: 0.0
      gae_lambda: 0.0
      reward_transform: log
      learning_rate: lin_3.0e-4
      structure: requirement
    default:dynamic:
      # The entropy state carries over but contracts fast (~0.3 per cycle near the optimum):
      # gamma 0.5 with a decaying rate tied myopic JointOptimal (-0.17% on the 10 test seeds,
      # +0.09% on 50 seeds, 1M steps: agents/trained/ppo_default_dynamic); gamma 0.9 at a
      # constant 3e-4 drifted to +2.5%. The requirement structure (stationary-bound floors, a
      # heuristic here) did worse: +0.51% (gamma 0.5) and +0.82% (gamma 0.8) on 50 seeds at
      # 1.5M, so structure stays "none" in this mode.
      structure: none
      gamma: 0.5
      learning_rate: lin_3.0e-4
    vehicular:dynamic:
      # Planning matters here (docs/sequential.md): at 100 kHz each loop's state contracts
      # by only 0.83-0.97 per cycle, so bits pay for tens of cycles: gamma 0.9. The
      # requirement floors (the stationary penalty point at unstable_penalty 1e5: about the
      # stability edge) keep a loop from being starved into a runaway state, which the
      # unstructured default-dynamic agent suffers on this preset
      # (agents/trained/ppo_vehicular_dynamic/README.md).
      structure: requirement
      gamma: 0.9
      gae_lambda: 0.9
    # Delayed CSI (default, csi_delay=1; agents/trained/ppo_default_delay1/README.md): the
    # env kwargs cannot key a section, so that agent's overrides are on its command line:
    # --env csi_delay=1 --env csi_history=16 --hyper "structure_kwargs={floor_gain: quantile}"
    # (floors at a per-loop quantile of the conditional law of this cycle's gain).
  sac:
    default:
      n_envs: 8
      normalize: {norm_obs: true, norm_reward: false, clip_obs: 10.0}
      policy: MlpPolicy
      reward_transform: none
      structure: none
      learning_rate: 1.0e-3
      buffer_size: 300000
      learning_starts: 5000
      batch_size: 512
      tau: 0.01
      gamma: 0.9
      train_freq: 1
      gradient_steps: 2
      ent_coef: auto
      policy_kwargs: {net_arch: [128, 128]}
    default:stationary:
      gamma: 0.0
      reward_transform: log
      target_entropy: -24.0
  td3:
    default:
      n_envs: 8
      normalize: {norm_obs: true, norm_reward: false, clip_obs: 10.0}
      policy: MlpPolicy
      reward_transform: none
      structure: none
      learning_rate: 1.0e-3
      buffer_size: 300000
      learning_starts: 5000
      batch_size: 512
      gamma: 0.9
      train_freq: 1
      gradient_steps: 2
      policy_kwargs: {net_arch: [128, 128]}
    default:stationary:
      gamma: 0.0
      reward_transform: log
  a2c:
    default:
      n_envs: 8
      normalize: {norm_obs: true, norm_reward: true, clip_obs: 10.0}
      policy: MlpPolicy
      reward_transform: none
      structure: none
      n_steps: 16
      learning_rate: 7.0e-4
      gamma: 0.9
      gae_lambda: 0.9
      policy_kwargs: {net_arch: [128, 128]}
    default:stationary:
      gamma: 0.0
      gae_lambda: 0.0
      reward_transform: log
