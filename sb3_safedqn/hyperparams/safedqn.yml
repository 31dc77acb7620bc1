# The training settings of this package, in rl-zoo3's format (keyed by env id), shipped with it
# (sb3_safedqn.hyperparams). Read by rl-zoo3 (python -m sb3_safedqn.zoo train, which reads this
# folder by default; see docs/zoo.md), the repository's experiments (python -m experiments paper,
# through experiments.jobs.settings) and its demo (examples/train_safedqn_freeflight.py). DQN,
# SafeDQN and RobustDQN train with the same settings, so dqn.yml and robustdqn.yml link to this file.
#
# env_kwargs are the training env's settings. They differ from the paper's setup in three
# documented and measured ways (docs/reproduction.md, python -m experiments ablation):
#   relative_positions: true   intruder and goal positions relative to the ownship (an option of
#                              the env's observation; the paper used absolute ones). With absolute
#                              positions no agent learned to reach the goal within our CPU budgets.
#   progress_reward: 1.0       shaping of the goal part by the progress towards the goal,
#                              (d_before - d_after) / 800 per decision. Without it the sparse +1 goal
#                              is rarely credited within the budget, and agents hold near the start.
#   conflict_penalty: -0.1     per env step in conflict: the reference code penalised a decision
#                              -0.5 when its last env step was in conflict, which in expectation is
#                              -0.1 per env step in conflict at the repeat of 5. The env's default,
#                              -0.5 per env step, is five times as hard as the paper's agents had.
# Evaluation uses the same observation settings with the env's default reward (the paper's): the
# experiments drop the reward settings (experiments.jobs.settings.evaluation_env_kwargs).
#
# n_envs: 16 FreeFlight envs stepped together; train_freq 1 is one step of all 16, so two
# gradient steps per 16 transitions. n_timesteps is the default budget of the experiments.
#
# Other recipes for FreeFlight are entries keyed freeflight/FreeFlight-v0@<name> (the demo's
# --recipe <name>; experiments.jobs.settings reads them). rl-zoo3 reads only the env id's entry (and
# a key "default" for envs without one, so no recipe is named that). A recipe can take this entry's
# values through YAML's merge key and change some; a changed env_kwargs replaces the whole mapping:
#   freeflight/FreeFlight-v0@<name>:
#     <<: *freeflight
#     n_timesteps: <the budget its schedules were tuned for>
#     learning_rate: <...>
freeflight/FreeFlight-v0: &freeflight
  n_timesteps: !!float 8e5
  policy: 'MlpPolicy'
  n_envs: 16
  env_kwargs:
    relative_positions: true
    progress_reward: 1.0
    conflict_penalty: -0.1
  learning_rate: !!float 3e-4
  buffer_size: 300000
  batch_size: 128
  learning_starts: 5000
  train_freq: 1
  gradient_steps: 2
  tau: 1.0
  target_update_interval: 4000
  exploration_fraction: 0.3
  exploration_final_eps: 0.02
  gamma: 0.99
  policy_kwargs: "dict(net_arch=[128, 64, 32])"

# highway-env's highway-fast-v0 (python -m sb3_safedqn.zoo train --algo safedqn --env highway-fast-v0
# --gym-packages highway_env). Its reward is a normalised mix of terms, reported one by one in
# info["rewards"]; sb3_safedqn.wrappers.RewardTermsToSplit makes the reward split: the total is
# highway-env's own weighting (its default config: collision -1, right lane 0.1, high speed 0.4),
# unnormalised, and the collision term is the safety part. The hyperparameters are highway-env's
# DQN example's (scripts/sb3_highway_dqn.py), for DQN and SafeDQN alike.
highway-fast-v0:
  n_timesteps: !!float 2e4
  policy: 'MlpPolicy'
  env_wrapper:
    - sb3_safedqn.wrappers.RewardTermsToSplit:
        weights: {collision_reward: -1.0, right_lane_reward: 0.1, high_speed_reward: 0.4}
        safety_terms: [collision_reward]
  learning_rate: !!float 5e-4
  buffer_size: 15000
  learning_starts: 200
  batch_size: 32
  gamma: 0.8
  train_freq: 1
  gradient_steps: 1
  target_update_interval: 50
  exploration_fraction: 0.7
  policy_kwargs: "dict(net_arch=[256, 256])"
