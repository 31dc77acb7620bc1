"""SafeDQN on a standard Gymnasium env: CartPole-v1 with a cost for leaving a safe zone in the middle of the track.

The env knows nothing about SafeDQN. A small wrapper reports a Safety-Gymnasium-style cost
(``info["cost"] = 1`` while the cart is more than 0.5 from the centre), and the
:class:`~sb3_safedqn.wrappers.CostToSafetyReward` adapter turns it into the reward-split protocol:
``reward = 1 - cost_weight * cost`` and ``info["safety_reward"] = -cost_weight * cost``. DQN and
SafeDQN then train on the very same env, with the same budget and hyperparameters.

    python examples/safedqn_on_your_env.py [--steps 40000] [--seed 0]
"""

import argparse

import gymnasium as gym
import numpy as np
from stable_baselines3 import DQN

from sb3_safedqn import SafeDQN
from sb3_safedqn.evaluation import evaluate_safety
from sb3_safedqn.wrappers import CostToSafetyReward

parser = argparse.ArgumentParser()
parser.add_argument("--steps", type=int, default=40_000)
parser.add_argument("--seed", type=int, default=0)
args = parser.parse_args()

SAFE_ZONE = 0.5  # |cart position| beyond this costs 1 per step (the track ends at 2.4)


class SafeZoneCost(gym.Wrapper):
    """Report a cost in info, as Safety-Gymnasium does, and the events evaluate_safety counts."""

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        outside = abs(obs[0]) > SAFE_ZONE
        info.update(cost=float(outside), is_conflict=bool(outside), is_collision=bool(terminated), is_success=bool(truncated))
        return obs, reward, terminated, truncated, info


def make_env():
    return CostToSafetyReward(SafeZoneCost(gym.make("CartPole-v1")), cost_weight=0.5)


# 1. The same hyperparameters for both (a standard CartPole DQN setting).
hyperparameters = dict(
    learning_rate=1e-3, buffer_size=50_000, learning_starts=1000, batch_size=64, gamma=0.99, train_freq=4,
    target_update_interval=500, exploration_fraction=0.2, exploration_final_eps=0.02,
    policy_kwargs=dict(net_arch=[64, 64]), seed=args.seed,
)  # fmt: skip

# 2. Train. DQN sees the total reward; SafeDQN splits it into goal (1 per step) and safety (-0.5 per step outside).
#    CartPole has two actions, and with two actions the paper's mean threshold always keeps exactly
#    one (the safer), so the goal head would have no say. A fixed threshold of -0.5 keeps every
#    action whose expected discounted cost is under one step outside the zone.
dqn = DQN("MlpPolicy", make_env(), **hyperparameters).learn(args.steps, progress_bar=True)
safedqn = SafeDQN("MlpPolicy", make_env(), safety_threshold=-0.5, **hyperparameters).learn(args.steps, progress_bar=True)

# 3. Evaluate both on the same 50 seeded episodes. Here "conflict rate" is the fraction of steps
#    outside the safe zone and "collision" a pole that fell (or a cart that left the track).
print(f"\nCartPole-v1 with a safe zone |x| <= {SAFE_ZONE}, {args.steps} steps each, seed {args.seed}")
print(f"{'model':<8} {'episode length':>15} {'steps outside zone':>19} {'pole fell':>10} {'return':>8}")
for name, model in (("DQN", dqn), ("SafeDQN", safedqn)):
    metrics = evaluate_safety(model, make_env(), seeds=range(1000, 1050))
    length = np.mean(metrics.records.env_steps)
    outside, fell = 100 * metrics.conflict_rate, 100 * metrics.collision_rate
    print(f"{name:<8} {length:>15.1f} {outside:>18.1f}% {fell:>9.0f}% {metrics.mean_score:>8.1f}")
