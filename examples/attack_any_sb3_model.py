"""Attack SB3 models you already have: PPO, DQN and QR-DQN on CartPole-v1, under FGSM at several epsilons.

For each model it reports the clean return, the return when every decision is attacked
(uniform timing at frequency 1), under the strategically-timed attack (beta = 0.2: attack only
where the model strongly prefers one action), and under a uniform attack at the strategically-timed
attack's measured frequency (the matched-frequency comparison of the paper).

Models are trained on first use and saved under ``--models`` (default ``examples/models``);
later runs load them. The first run trains about 180,000 steps in all (a few minutes on 2 CPU
cores); ``--short`` trains a tenth of that (models that balance less well, saved apart) and plays
fewer episodes, to see the script work in well under a minute.

    python examples/attack_any_sb3_model.py [--episodes 20] [--epsilons 0.01 0.05 0.1 0.2] [--short]
"""

import argparse
import os

import gymnasium as gym
import numpy as np
import torch as th
from sb3_contrib import QRDQN
from stable_baselines3 import DQN, PPO
from stable_baselines3.common.env_util import make_vec_env

from sb3_safedqn.attacks import FGSM, Always, StrategicallyTimed, Uniform, VecAttack

# 1. Three models of different kinds, trained with standard CartPole settings (or loaded).
# DQN and QR-DQN use rl-baselines3-zoo's tuned CartPole-v1 settings.
ZOO_DQN = dict(
    learning_rate=2.3e-3,
    batch_size=64,
    buffer_size=100_000,
    learning_starts=1000,
    gamma=0.99,
    target_update_interval=10,
    train_freq=256,
    gradient_steps=128,
    exploration_fraction=0.16,
    exploration_final_eps=0.04,
)
RECIPES = {
    "PPO": (PPO, dict(n_steps=256, batch_size=64, n_epochs=10, learning_rate=3e-4, ent_coef=0.0), 60_000),
    "DQN": (DQN, dict(**ZOO_DQN, policy_kwargs=dict(net_arch=[256, 256])), 70_000),
    "QR-DQN": (QRDQN, dict(**ZOO_DQN, policy_kwargs=dict(net_arch=[256, 256], n_quantiles=10)), 50_000),
}


def load_or_train(folder: str, seed: int, short: bool = False) -> dict:
    os.makedirs(folder, exist_ok=True)
    models = {}
    for name, (cls, kwargs, steps) in RECIPES.items():
        if short:  # a tenth of the budget (the replay warm-up shrinks with it), under its own file name
            steps, kwargs = steps // 10, {**kwargs, "learning_starts": 100} if "learning_starts" in kwargs else kwargs
        path = os.path.join(folder, f"cartpole_{name.lower().replace('-', '')}{'_short' if short else ''}.zip")
        if os.path.exists(path):
            models[name] = cls.load(path)
        else:
            print(f"training {name} for {steps} steps ...", flush=True)
            models[name] = cls("MlpPolicy", gym.make("CartPole-v1"), seed=seed, **kwargs).learn(steps)
            models[name].save(path)
    return models


# 2. Play seeded episodes through an attacked VecEnv. The attack wraps the VecEnv the model acts in.
def play(model, episodes: int, seed: int, perturbation=None, timing=None) -> tuple[float, float]:
    venv = make_vec_env("CartPole-v1", n_envs=4, seed=seed)
    env = VecAttack(venv, model, perturbation, timing=timing, seed=seed) if perturbation else venv
    obs = env.reset()
    returns, current = [], np.zeros(4)
    while len(returns) < episodes:
        actions, _ = model.predict(obs, deterministic=True)
        obs, rewards, dones, _ = env.step(actions)
        current += rewards
        for i in np.flatnonzero(dones):
            returns.append(current[i])
            current[i] = 0.0
    frequency = env.stats.frequency if perturbation else 0.0
    return float(np.mean(returns[:episodes])), frequency


# 3. The table: model x timing x epsilon -> mean return and attack frequency.
def main(episodes: int, epsilons: list[float], beta: float, models_folder: str, seed: int, short: bool = False) -> None:
    # The networks are small: one torch thread trains as fast, and more threads slow a busy machine down many times over.
    th.set_num_threads(1)
    models = load_or_train(models_folder, seed, short)
    print(f"\nCartPole-v1, {episodes} episodes per row, FGSM on the model's action scores (seed {seed})")
    print(f"{'model':<7} {'timing':<28} {'epsilon':>7} {'return':>8} {'attack freq.':>12}")
    for name, model in models.items():
        clean, _ = play(model, episodes, seed)
        print(f"{name:<7} {'none (clean)':<28} {'-':>7} {clean:>8.1f} {0:>11.0%}")
        for epsilon in epsilons:
            always, f_always = play(model, episodes, seed, FGSM(epsilon), Always())
            strategic, f_strategic = play(model, episodes, seed, FGSM(epsilon), StrategicallyTimed(beta))
            matched, f_matched = play(model, episodes, seed, FGSM(epsilon), Uniform(f_strategic))
            print(f"{name:<7} {'uniform, every decision':<28} {epsilon:>7.2f} {always:>8.1f} {f_always:>11.0%}")
            print(f"{name:<7} {f'strategic, beta={beta}':<28} {epsilon:>7.2f} {strategic:>8.1f} {f_strategic:>11.0%}")
            print(f"{name:<7} {'uniform, matched frequency':<28} {epsilon:>7.2f} {matched:>8.1f} {f_matched:>11.0%}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--epsilons", type=float, nargs="+", default=[0.01, 0.05, 0.1, 0.2])
    parser.add_argument("--beta", type=float, default=0.2)
    parser.add_argument("--models", default="examples/models")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--short", action="store_true", help="train a tenth of the budget, play 4 episodes at one epsilon")
    args = parser.parse_args()
    if args.short:
        args.episodes, args.epsilons = min(args.episodes, 4), args.epsilons[-1:]
    main(args.episodes, args.epsilons, args.beta, args.models, args.seed, args.short)
