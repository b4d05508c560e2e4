# Defaults for PPO-Lagrangian (agents.lagrangian) on esor_gym/Segway-v0 (merged under the user's config).
env: esor_gym/Segway-v0
algo: ppo_lagrangian
action_repeat: 5           # one decision every 0.05 s: fast enough for the unstable pitch
features: estimates
env_kwargs:
  disturbance: random      # (d1, d2) amplitudes, periods and phases drawn per episode
total_timesteps: 100000
n_envs: 4
# Initial action noise std 1 (log_std_init 0) and a small entropy bonus: with std 0.6 and no
# bonus, 2 of 3 seeds of the shielded arm settled on pushing against the pitch barrier with
# saturated voltages (intervention rate 0.93), where the shield cuts every proposal to the same
# input and the policy gradient vanishes.
policy_kwargs: {net_arch: [64, 64], log_std_init: 0.0}
# Measured at 120,000 decisions, seeds 0/1/2: 14871/14397/13709 training violation periods
# (mean 14326; 22855 while the cost critic was fitted to misaligned rows, see agents.lagrangian).
algo_kwargs:
  # The constraint: expected violation periods (info['cost']) per episode <= cost_budget.
  cost_budget: 0.0
  lagrangian_lr: 0.05       # dual ascent step on lambda per rollout
  cost_vf_lr: 0.001
  cost_vf_epochs: 20        # as on the ACC (agents/configs/acc_ppo_lagrangian.yaml); 5 not re-measured here
  learning_rate: 0.001
  n_steps: 256
  batch_size: 256
  n_epochs: 10
  gamma: 0.99
  gae_lambda: 0.95
  ent_coef: 0.005
  # No gradient-norm clipping: the value loss on the -2000 fall penalty dominates the joint
  # gradient norm, so the default clip (0.5) shrinks the policy's update to almost nothing.
  max_grad_norm: 1.0e+9
checkpoint_freq: 20000
# The returns are hundreds over the value horizon (-0.5 per period at the start): scaled by 0.01
# the value function reaches them (explained variance 0.96 instead of about 0 unscaled).
reward_scale: 0.01
