# rl-zoo3 hyperparameters: SAC behind the ESOR shield (see ppo.yml for the command; --algo sac).
esor_gym/ACC-v0:
  env_wrapper:
    - shields.SafetyShield:
        method: esor
    - agents.envs.EstimateObservation:
        features: estimates
    - agents.envs.ActionRepeat:
        repeat: 10
  n_timesteps: !!float 1e5
  policy: MlpPolicy
  policy_kwargs: "dict(net_arch=[64, 64])"
  learning_rate: !!float 3e-4
  buffer_size: 100000
  learning_starts: 1000
  batch_size: 256
  gamma: 0.98
  # Safety figures in rl-zoo3's logs: cost, violations and interventions per episode (TensorBoard
  # "safety/*" and logs/zoo/safety-acc-sac/episodes.csv).
  callback:
    - agents.callbacks.SafetyCallback:
        log_dir: logs/zoo/safety-acc-sac

esor_gym/Segway-v0:
  env_wrapper:
    - shields.SafetyShield:
        method: esor
        certify: warn  # the Segway shield is not certified (see README, Certified safety)
    - agents.envs.EstimateObservation:
        features: estimates
    - agents.envs.ActionRepeat:
        repeat: 5
  n_timesteps: !!float 1e5
  policy: MlpPolicy
  policy_kwargs: "dict(net_arch=[64, 64])"
  learning_rate: !!float 3e-4
  buffer_size: 100000
  learning_starts: 1000
  batch_size: 256
  gamma: 0.98
  # Safety figures in rl-zoo3's logs: cost, violations and interventions per episode (TensorBoard
  # "safety/*" and logs/zoo/safety-segway-sac/episodes.csv).
  callback:
    - agents.callbacks.SafetyCallback:
        log_dir: logs/zoo/safety-segway-sac
