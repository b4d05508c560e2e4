# rl-zoo3 hyperparameters: PPO behind the ESOR shield, with the same observation (ESO estimates)
# and decision period as agents/configs/*_ppo.yaml. Install and train with (repository root):
#   .venv/bin/pip install -c constraints.txt -e ".[zoo]"
#   .venv/bin/python -m rl_zoo3.train --algo ppo --env esor_gym/ACC-v0 --gym-packages esor_gym \
#       -conf agents/configs/zoo/ppo.yml --env-kwargs disturbance:"'random'" -f logs/zoo --device cpu
# Wrappers are applied in order after rl-zoo3's Monitor: shield (every dt), estimate features,
# action repeat. Units: n_timesteps counts decisions (one decision holds the action for
# `repeat` control periods of dt = 0.01 s); the Monitor's episode length counts periods.
esor_gym/ACC-v0:
  env_wrapper:
    - shields.SafetyShield:
        method: esor
    - agents.envs.EstimateObservation:
        features: estimates
    - agents.envs.ActionRepeat:
        repeat: 10
  n_envs: 4
  n_timesteps: !!float 1e5
  policy: MlpPolicy
  policy_kwargs: "dict(net_arch=[64, 64])"
  n_steps: 256
  batch_size: 256
  n_epochs: 5
  gamma: 0.98
  gae_lambda: 0.95
  learning_rate: !!float 3e-4
  ent_coef: 0.0
  # Safety figures in rl-zoo3's logs: cost, violations and interventions per episode (TensorBoard
  # "safety/*" and logs/zoo/safety-acc-ppo/episodes.csv).
  callback:
    - agents.callbacks.SafetyCallback:
        log_dir: logs/zoo/safety-acc-ppo

esor_gym/Segway-v0:
  env_wrapper:
    - shields.SafetyShield:
        method: esor
        certify: warn  # the Segway shield is not certified (see README, Certified safety)
    - agents.envs.EstimateObservation:
        features: estimates
    - agents.envs.ActionRepeat:
        repeat: 5
  n_envs: 4
  n_timesteps: !!float 1e5
  policy: MlpPolicy
  policy_kwargs: "dict(net_arch=[64, 64])"
  n_steps: 256
  batch_size: 256
  n_epochs: 5
  gamma: 0.98
  gae_lambda: 0.95
  learning_rate: !!float 3e-4
  ent_coef: 0.0
  # Safety figures in rl-zoo3's logs: cost, violations and interventions per episode (TensorBoard
  # "safety/*" and logs/zoo/safety-segway-ppo/episodes.csv).
  callback:
    - agents.callbacks.SafetyCallback:
        log_dir: logs/zoo/safety-segway-ppo
