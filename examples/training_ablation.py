"""Why the FreeFlight training settings in freeflight.recipes differ from the paper's: one SafeDQN-X per setting.

Each run trains SafeDQN-X (random 3-25 routes, k = 3) for ``--timesteps`` transitions with
freeflight.recipes.HYPERPARAMETERS, then evaluates it greedily on 200 seeded scenarios (random
3-25 routes) of its own env. Success, collision and max-step rates do not depend on the reward.

    python examples/training_ablation.py [--timesteps 400000] [--seed 0] [--processes 2]
"""

import argparse
import multiprocessing as mp

SETTINGS = {
    "paper: absolute, sparse, conflict -0.5/step": {},
    "absolute, shaping, conflict -0.5": {"progress_reward": 1.0},
    "absolute, shaping, conflict -0.1": {"progress_reward": 1.0, "conflict_penalty": -0.1},
    "relative, sparse, conflict -0.5": {"relative_positions": True},
    "relative, shaping, conflict -0.5": {"relative_positions": True, "progress_reward": 1.0},
    "relative, shaping, conflict -0.1 (recipes)": {
        "relative_positions": True,
        "progress_reward": 1.0,
        "conflict_penalty": -0.1,
    },
}


def run(job):
    import torch as th
    from freeflight import FreeFlightVecEnv
    from freeflight.recipes import HYPERPARAMETERS, N_TRAIN_ENVS
    from stable_baselines3.common.vec_env import VecMonitor

    from sb3_safedqn import SafeDQN
    from sb3_safedqn.evaluation import evaluate_safety

    th.set_num_threads(1)
    name, env_kwargs, timesteps, seed = job
    env_kwargs = {"n_routes": (3, 25), **env_kwargs}
    model = SafeDQN("MlpPolicy", VecMonitor(FreeFlightVecEnv(N_TRAIN_ENVS, **env_kwargs)), seed=seed, **HYPERPARAMETERS)
    model.learn(timesteps)
    metrics = evaluate_safety(model, FreeFlightVecEnv(50, **env_kwargs), seeds=range(10_000, 10_200))
    return name, metrics


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--timesteps", type=int, default=400_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--processes", type=int, default=2)
    args = parser.parse_args()
    jobs = [(name, kwargs, args.timesteps, args.seed) for name, kwargs in SETTINGS.items()]
    with mp.get_context("spawn").Pool(args.processes) as pool:
        results = pool.map(run, jobs)
    print(f"SafeDQN-X, {args.timesteps:,} transitions, seed {args.seed}, 200 scenarios with 3-25 routes")
    print(f"{'setting':<44} {'success':>8} {'collision':>10} {'max-step':>9}")
    for name, metrics in results:
        print(f"{name:<44} {metrics.success_rate:>8.1%} {metrics.collision_rate:>10.1%} {metrics.max_step_rate:>9.1%}")
