# Defaults for PPO-Lagrangian (agents.lagrangian) on esor_gym/PointMass-v0 (merged under the
# user's config). The settings are the ACC's (acc_ppo_lagrangian.yaml); untuned here.
env: esor_gym/PointMass-v0
algo: ppo_lagrangian
action_repeat: 10          # one decision every 0.1 s; the shield still filters every 0.01 s
features: estimates
env_kwargs:
  wind: random             # independent sinusoids per axis, amplitude <= 0.2 m/s^2, period 5-20 s
total_timesteps: 100000
n_envs: 4
policy_kwargs: {net_arch: [64, 64]}
algo_kwargs:
  # The constraint: expected violation periods (info['cost']) per episode <= cost_budget.
  cost_budget: 0.0
  lagrangian_lr: 0.05       # dual ascent step on lambda per rollout
  cost_vf_lr: 0.001
  cost_vf_epochs: 20
  learning_rate: 0.001
  n_steps: 256
  batch_size: 256
  n_epochs: 10
  gamma: 0.98
  gae_lambda: 0.95
  ent_coef: 0.0
checkpoint_freq: 20000
reward_scale: 0.01         # returns are tens to hundreds; the termination penalty is 400
