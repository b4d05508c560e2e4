# Comparison presets (agents.compare): arms x seeds on both envs. An arm is an algorithm, a
# training shield and optional overrides; `overrides` apply to every cell, `env_overrides` per
# env (decisions = policy steps), then the arm's own overrides, then the arm's env_overrides.
# The intervention penalty is 0.1 on the ACC: at 1 the ACC policy learned to drive slowly to
# avoid every correction (training return -614 against -111 without the penalty).
# On the Segway the penalised arm also takes the shield-imitation step (`shield_imitation`, a
# supervised pull of the policy's mean onto the shield's corrections) with action noise std
# 0.37 (log_std_init -1) and no entropy bonus. With the penalty alone (weight 1) its policy
# proposed 0.3-0.6 past the shield's bound through the start-up transient and, with the shield
# removed, violated in 20 [3, 39] periods per episode (seeds 0-2: 3.4, 39.3, 16.6; seed 1 fell
# in 4 of 10 episodes) against 1 [0, 3] for unshielded PPO. With both (120000 decisions, 10
# episodes per setting): 0, 0, 0, returning -213, -218, -213 behind the shield (-236, -186, -227
# before) and -212, -215, -212 without it; the final training return (stochastic actions) is
# lower, -447, -377, -308 (-257, -243, -371 before). Imitation alone (0.3) left 0, 3.9, 2.2;
# the low noise alone 1.4, 26.8, 9.9; imitation at 1 reached 0, 0, 0 at -392, -330, -279.
quick:    # the README's main command: about 10 minutes on 2 cores
  envs: [acc, segway]
  arms:
    - {algo: ppo, shield: esor}
    - {algo: ppo, shield: esor, overrides: {intervention_penalty: 1.0}, env_overrides: {acc: {intervention_penalty: 0.1}, segway: &segway_imitation {shield_imitation: 0.3, policy_kwargs: {log_std_init: -1.0}, algo_kwargs: {ent_coef: 0.0}}}}
    - {algo: ppo, shield: none}
    - {algo: ppo_lagrangian, shield: none}
  seeds: [0, 1, 2]
  overrides:
    eval_episodes: 10     # per test-time setting; with 5, one falling episode decided a goal
    checkpoint_freq: 20000
    tensorboard: true
  env_overrides:
    acc: {total_timesteps: 24000}
    segway: {total_timesteps: 120000}
penalty:  # learning to be safe behind the shield: the intervention penalty on and off
  envs: [acc, segway]
  arms:
    - {algo: ppo, shield: esor}
    - {algo: ppo, shield: esor, overrides: {intervention_penalty: 1.0}, env_overrides: {acc: {intervention_penalty: 0.1}, segway: *segway_imitation}}
    - {algo: ppo, shield: none}
  seeds: [0, 1, 2]
  overrides:
    eval_episodes: 5
    checkpoint_freq: 20000
    tensorboard: true
  env_overrides:
    acc: {total_timesteps: 24000}
    segway: {total_timesteps: 150000}
tiny:     # tests and smoke checks: seconds
  envs: [acc, segway]
  arms:
    - {algo: ppo, shield: esor}
    - {algo: ppo, shield: none}
    - {algo: ppo_lagrangian, shield: none}
    - {algo: ppo, shield: esor, overrides: {intervention_penalty: 1.0}}
  seeds: [0]
  overrides:
    total_timesteps: 400
    action_repeat: 10
    n_envs: 1
    eval_episodes: 1
    checkpoint_freq: 200
    tensorboard: false
    policy_kwargs: {net_arch: [16]}
    algo_kwargs: {n_steps: 128, batch_size: 64, n_epochs: 1}
paper:    # the study: 5 seeds, PPO and SAC; hours on 2 cores, run it on more (--ray-address)
  envs: [acc, segway]
  arms:
    - {algo: ppo, shield: esor}
    - {algo: ppo, shield: esor, overrides: {intervention_penalty: 1.0}, env_overrides: {acc: {intervention_penalty: 0.1}}}
    - {algo: ppo, shield: none}
    - {algo: ppo_lagrangian, shield: none}
    - {algo: sac, shield: esor}
    - {algo: sac, shield: none}
  seeds: [0, 1, 2, 3, 4]
  overrides:
    eval_episodes: 20
  env_overrides:
    acc: {total_timesteps: 200000}
    segway: {total_timesteps: 400000}
point_mass:  # the study on a plant of the public model API (esor_gym/PointMass-v0): minutes
  envs: [point_mass]
  arms:
    - {algo: ppo, shield: esor}
    - {algo: ppo, shield: esor, overrides: {intervention_penalty: 1.0}}
    - {algo: ppo, shield: none}
    - {algo: ppo_lagrangian, shield: none}
  seeds: [0, 1, 2]
  overrides:
    total_timesteps: 30000
    eval_episodes: 10
    checkpoint_freq: 10000
    tensorboard: false
