"""SafeDQN on a standard Gymnasium env: CartPole-v1 with a cost for leaving a safe zone in the middle of the track.

The env knows nothing about SafeDQN. A small wrapper reports a Safety-Gymnasium-style cost
(``info["cost"] = 1`` while the cart is more than 0.5 from the centre), and the
:class:`~sb3_safedqn.wrappers.CostToSafetyReward` adapter turns it into the reward-split protocol:
``reward = 1 - cost_weight * cost`` and ``info["safety_reward"] = -cost_weight * cost``. DQN and
SafeDQN then train on the very same env, with the same budget and hyperparameters.

The evaluation reads only what the env reports: no collision, conflict or success flags, so those
keys are None, and a step with a negative safety part (outside the zone) counts as a step in
conflict. CartPole's own outcome is its time limit: an episode that ends before 500 steps ended
because the pole fell (or the cart left the track), so "pole fell" is 1 - the max-step rate.

    python examples/safedqn_on_your_env.py [--steps 40000] [--seed 0]
"""

import argparse

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import DQN

from sb3_safedqn import SafeDQN
from sb3_safedqn.evaluation import evaluate_safety
from sb3_safedqn.wrappers import CostToSafetyReward

SAFE_ZONE = 0.5  # |cart position| beyond this costs 1 per step (the track ends at 2.4)


class SafeZoneCost(gym.Wrapper):
    """Report a cost in info, as Safety-Gymnasium does: 1 while the cart is outside the safe zone."""

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {**info, "cost": float(abs(obs[0]) > SAFE_ZONE)}


def make_env() -> gym.Env:
    return CostToSafetyReward(SafeZoneCost(gym.make("CartPole-v1")), cost_weight=0.5)


def main(steps: int, seed: int) -> None:
    # The networks are small: one torch thread trains as fast, and more threads slow a busy machine down many times over.
    th.set_num_threads(1)
    # 1. The same hyperparameters for both (a standard CartPole DQN setting).
    hyperparameters = dict(
        learning_rate=1e-3, buffer_size=50_000, learning_starts=1000, batch_size=64, gamma=0.99, train_freq=4,
        target_update_interval=500, exploration_fraction=0.2, exploration_final_eps=0.02,
        policy_kwargs=dict(net_arch=[64, 64]), seed=seed,
    )  # fmt: skip

    # 2. Train. DQN sees the total reward; SafeDQN splits it into goal (1 per step) and safety (-0.5 per step outside).
    #    CartPole has two actions, and with two actions the paper's mean threshold always keeps exactly
    #    one (the safer), so the goal head would have no say. A fixed threshold of -0.5 keeps every
    #    action whose expected discounted cost is under one step outside the zone.
    dqn = DQN("MlpPolicy", make_env(), **hyperparameters).learn(steps, progress_bar=True)
    safedqn = SafeDQN("MlpPolicy", make_env(), safety_threshold=-0.5, **hyperparameters).learn(steps, progress_bar=True)

    # 3. Evaluate both on the same 50 seeded episodes, with the keys this env has: only the safety part.
    outcome_keys = dict(collision_key=None, success_key=None, conflict_key=None, safety_key="safety_reward")
    print(f"\nCartPole-v1 with a safe zone |x| <= {SAFE_ZONE}, {steps} steps each, seed {seed}")
    print(f"{'model':<8} {'episode length':>15} {'steps outside zone':>19} {'pole fell':>10} {'return':>8}")
    for name, model in (("DQN", dqn), ("SafeDQN", safedqn)):
        metrics = evaluate_safety(model, make_env(), seeds=range(1000, 1050), **outcome_keys)
        length = np.mean(metrics.records.env_steps)
        outside, fell = 100 * metrics.conflict_rate, 100 * (1 - metrics.max_step_rate)
        print(f"{name:<8} {length:>15.1f} {outside:>18.1f}% {fell:>9.0f}% {metrics.mean_score:>8.1f}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=40_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    main(args.steps, args.seed)
