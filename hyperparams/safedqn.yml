# The FreeFlight training settings of this repository, in rl-zoo3's format (keyed by env id).
# Read by the experiments (python -m experiments.paper, through experiments.settings), the demo
# (examples/train_safedqn_freeflight.py) and rl-zoo3 (--conf-file hyperparams/safedqn.yml).
# DQN and SafeDQN train with the same settings, so dqn.yml is a link to this file.
#
# env_kwargs are the training env's settings. They differ from the paper's setup in three
# documented and measured ways (docs/reproduction.md, python -m experiments.ablation):
#   relative_positions: true   intruder and goal positions relative to the ownship (an option
#                              DESIGN.md allows; the paper used absolute ones). With absolute
#                              positions no agent learned to reach the goal within our CPU budgets.
#   progress_reward: 1.0       shaping of the goal part by the progress towards the goal,
#                              (d_before - d_after) / 800 per decision. Without it the sparse +1 goal
#                              is rarely credited within the budget, and agents hold near the start.
#   conflict_penalty: -0.1     per env step in conflict: the reference code penalised a decision
#                              -0.5 when its last env step was in conflict, which in expectation is
#                              -0.1 per env step in conflict at the repeat of 5. The env's default,
#                              -0.5 per env step, is five times as hard as the paper's agents had.
# Evaluation uses the same observation settings with the env's default (DESIGN) reward: the
# experiments drop the reward settings (experiments.settings.evaluation_env_kwargs).
#
# n_envs: 16 FreeFlight envs stepped together; train_freq 1 is one step of all 16, so two
# gradient steps per 16 transitions. n_timesteps is the default budget of the experiments.
freeflight/FreeFlight-v0:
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
