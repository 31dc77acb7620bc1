from sb3_safedqn.safedqn.policies import CnnPolicy, MlpPolicy, MultiInputPolicy, SafeDQNPolicy, SafeQNetwork, SafeQValues
from sb3_safedqn.safedqn.safedqn import SafeDQN, safe_td_losses

__all__ = [
    "CnnPolicy",
    "MlpPolicy",
    "MultiInputPolicy",
    "SafeDQN",
    "SafeDQNPolicy",
    "SafeQNetwork",
    "SafeQValues",
    "safe_td_losses",
]
