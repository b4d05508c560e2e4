# Defaults for SAC on esor_gym/PointMass-v0 (merged under the user's config). The settings
# are the ACC's (acc_sac.yaml); untuned here.
env: esor_gym/PointMass-v0
algo: sac
action_repeat: 10          # one decision every 0.1 s; the shield still filters every 0.01 s
features: estimates
env_kwargs:
  wind: random             # independent sinusoids per axis, amplitude <= 0.2 m/s^2, period 5-20 s
total_timesteps: 100000
n_envs: 1
policy_kwargs: {net_arch: [64, 64]}
algo_kwargs:
  learning_rate: 0.0003
  buffer_size: 100000
  learning_starts: 1000
  batch_size: 256
  gamma: 0.98
  train_freq: 1
  gradient_steps: 1
checkpoint_freq: 20000
reward_scale: 0.01         # returns are tens to hundreds; the termination penalty is 400
