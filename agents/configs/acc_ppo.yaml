# Defaults for PPO on esor_gym/ACC-v0 (merged under the user's config).
env: esor_gym/ACC-v0
algo: ppo
action_repeat: 10          # one decision every 0.1 s; the shield still filters every 0.01 s
features: estimates
env_kwargs:
  disturbance: random      # d0 amplitude, period and phase drawn per episode
  # A lead the ego car can follow under every admissible d0 (see agents.evaluation):
  lead_profile: {class: RandomStopAndGo, v_high: [16.0, 20.0], v_low_fraction: [0.6, 0.9], accel: [0.2, 1.0]}
total_timesteps: 100000
n_envs: 4
policy_kwargs: {net_arch: [64, 64]}
algo_kwargs:
  # 40 gradient steps per rollout at 1e-3 (was 20 at 3e-4): the policy barely moved before
  # (approx_kl about 0.001 per update, std still 1.0 after 24k decisions).
  learning_rate: 0.001
  n_steps: 256
  batch_size: 256
  n_epochs: 10
  gamma: 0.98
  gae_lambda: 0.95
  ent_coef: 0.0
checkpoint_freq: 20000
# The -2000 collision penalty, unscaled, left the value function at an explained variance of
# about 0 and its loss dominating the clipped gradient; scaled by 0.01 it reaches 0.5-0.9.
reward_scale: 0.01
