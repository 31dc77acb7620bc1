"""The training settings our FreeFlight results use: the demo, the examples and the paper reproduction.

They differ from the paper's setup in three documented ways, each measured (docs/reproduction.md):

* ``relative_positions=True``: intruder and goal positions relative to the ownship (an option
  DESIGN.md allows; the paper used absolute ones). With absolute positions no agent learned to reach
  the goal within our CPU budgets.
* ``progress_reward=1.0`` during training only: potential-based shaping of the goal part
  (Ng et al., 1999), which telescopes over an episode. Without it the sparse +1 goal is rarely
  credited within the budget, and agents learn to hold near the start.
* ``conflict_penalty=-0.1`` per env step during training: the reference code penalised a decision
  with -0.5 when its *last* env step was in conflict, which in expectation is -0.1 per env step in
  conflict at the repeat of 5. The env's default, -0.5 per env step, penalises conflicts five times
  as hard as the paper's agents were trained with.

Evaluation uses ``EVAL_ENV_KWARGS``: the same observation, the env's default (DESIGN) reward.
"""

TRAIN_ENV_KWARGS = {"relative_positions": True, "progress_reward": 1.0, "conflict_penalty": -0.1}
EVAL_ENV_KWARGS = {"relative_positions": True}
N_TRAIN_ENVS = 16

#: Shared by DQN and SafeDQN (the same budget and hyperparameters for both). ``train_freq=1`` is one
#: step of all ``N_TRAIN_ENVS`` envs, so two gradient steps per 16 transitions.
HYPERPARAMETERS = {
    "learning_rate": 3e-4,
    "buffer_size": 300_000,
    "batch_size": 128,
    "learning_starts": 5000,
    "train_freq": 1,
    "gradient_steps": 2,
    "tau": 1.0,
    "target_update_interval": 4000,
    "exploration_fraction": 0.3,
    "exploration_final_eps": 0.02,
    "gamma": 0.99,
    "policy_kwargs": {"net_arch": [128, 64, 32]},
}
