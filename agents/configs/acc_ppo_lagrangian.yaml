# Defaults for PPO-Lagrangian (agents.lagrangian) on esor_gym/ACC-v0 (merged under the user's config).
env: esor_gym/ACC-v0
algo: ppo_lagrangian
action_repeat: 10          # one decision every 0.1 s; the shield still filters every 0.01 s
features: estimates
env_kwargs:
  disturbance: random      # d0 amplitude, period and phase drawn per episode
  # A lead the ego car can follow under every admissible d0 (see agents.evaluation):
  lead_profile: {class: RandomStopAndGo, v_high: [16.0, 20.0], v_low_fraction: [0.6, 0.9], accel: [0.2, 1.0]}
total_timesteps: 100000
n_envs: 4
policy_kwargs: {net_arch: [64, 64]}
# Measured at 24,000 decisions, seeds 0/1/2: 1286/1847/3256 training violation periods (mean
# 2130; PPO 4421/1220/6611, mean 4084), final training return -123/-374/-189 (PPO -55/-40/-523).
# While the cost critic was fitted to rows of another env and step (n_envs 4, see
# agents.lagrangian), 4260/3812/12201 (mean 6758, more than PPO) and -49/-256/-1369.
algo_kwargs:
  # The constraint: expected violation periods (info['cost']) per episode <= cost_budget.
  cost_budget: 0.0
  lagrangian_lr: 0.05       # dual ascent step on lambda per rollout
  cost_vf_lr: 0.001
  # Seeds 0-2 at 24k decisions (mean): violations 2,130, return -229; at 5 epochs 2,591, -1,628.
  cost_vf_epochs: 20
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
