"""sb3-safedqn: SafeDQN, observation attacks and safety evaluation for Stable-Baselines3."""

from sb3_safedqn.common.dueling import DuelingDQNPolicy
from sb3_safedqn.common.safety import SafetyRewardError, ThresholdRule, safe_greedy
from sb3_safedqn.explanation import SafetyExplanation
from sb3_safedqn.robust import RobustDQN
from sb3_safedqn.safedqn import SafeDQN

__version__ = "0.1.0"

__all__ = [
    "DuelingDQNPolicy", "RobustDQN", "SafeDQN", "SafetyExplanation", "SafetyRewardError", "ThresholdRule", "__version__",
    "safe_greedy",
]  # fmt: skip
