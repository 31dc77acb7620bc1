"""Train SafeDQN-X on FreeFlight, evaluate it on paired scenarios, explain one state, save and load it (``make demo``).

SafeDQN-X: random 3-25 routes in every training episode, the 3 nearest intruders as state.
The training settings are the experiments' (hyperparams/safedqn.yml), or another recipe of that file
(``--recipe NAME``: its entry ``freeflight/FreeFlight-v0@NAME``). The default budget takes
2-5 minutes on 2 CPU cores. Outputs go to ``--out``: the model, and a PNG of one episode with the
safety value along the trajectory.

    python examples/train_safedqn_freeflight.py [--recipe default] [--timesteps 400000] [--seed 0] [--out demo_output]
"""

import argparse
import os
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import freeflight  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch as th  # noqa: E402
from freeflight import ACTION_NAMES, FreeFlightEnv, FreeFlightVecEnv  # noqa: E402
from freeflight.rendering import draw_airspace  # noqa: E402
from stable_baselines3.common.vec_env import VecMonitor  # noqa: E402

from sb3_safedqn import SafeDQN  # noqa: E402
from sb3_safedqn.evaluation import evaluate_safety  # noqa: E402

# The training settings live in hyperparams/*.yml (rl-zoo3's format); experiments.jobs.settings is
# their one reader. The experiments package sits at the repository root, next to examples/.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.jobs.settings import DEFAULT_RECIPE, TrainingSettings, load_settings  # noqa: E402

SETTINGS = load_settings("safedqn")
#: The default recipe's budget here: half the experiments' (its n_timesteps), a few minutes on 2 cores.
DEMO_TIMESTEPS = 400_000


def main(timesteps: int, seed: int, out: str, settings: TrainingSettings = SETTINGS) -> None:
    """Train, evaluate, explain, save and draw (the module docstring).

    :param timesteps: training transitions.
    :param seed: the model's seed.
    :param out: the output folder.
    :param settings: the training settings (a recipe of hyperparams/safedqn.yml).
    """
    os.makedirs(out, exist_ok=True)
    # The networks are small: one torch thread trains as fast, and more threads slow a busy machine down many times over.
    th.set_num_threads(1)

    # 1. Train. 16 FreeFlight envs stepped together; every reset draws 3-25 routes. The env reports
    #    the safety part of each reward in info["safety_reward"], which is all SafeDQN needs.
    #    (hyperparams/safedqn.yml explains the three ways these training settings differ from the paper's.)
    train_env = VecMonitor(FreeFlightVecEnv(settings.n_envs, n_routes=(3, 25), **settings.env_kwargs))
    model = SafeDQN(settings.policy, train_env, seed=seed, **settings.model_kwargs())
    model.learn(timesteps, progress_bar=True)

    # 2. Evaluate on 100 paired scenarios with 10 routes: any other model evaluated with the same
    #    scenarios meets exactly the same cases (same routes, starts, goals and noise). Evaluation
    #    uses the training observation with the env's default reward.
    scenarios = freeflight.paired_scenarios(100, n_routes=10, base_seed=20_000)
    metrics = evaluate_safety(model, FreeFlightVecEnv(50, **settings.eval_env_kwargs), scenarios=scenarios)
    print(f"\nSafeDQN-X (recipe {settings.recipe}) after {timesteps:,} transitions, 100 paired scenarios with 10 routes:")
    print(metrics)

    # 3. Explain one state: the first scenario's start.
    env = FreeFlightEnv(n_routes=10, **settings.eval_env_kwargs)
    obs, _ = env.reset(seed=scenarios[0][0], options=scenarios[0][1])
    explanation = model.explain(obs)
    print(f"\nThe start of scenario {scenarios[0][0]}: safety value V_safety = {explanation.safety_value:.4f}, "
          f"threshold = {explanation.threshold:.4f}")  # fmt: skip
    for action, name in enumerate(ACTION_NAMES):
        mark = "safe" if explanation.safe_actions[action] else "    "
        chosen = "<- action" if action == explanation.action else ""
        q_goal, q_safety = explanation.q_goal[action], explanation.q_safety[action]
        print(f"  {name:<20} Q_goal {q_goal:+.4f}  Q_safety {q_safety:+.4f}  {mark} {chosen}")

    # 4. Save and load: the loaded model acts exactly as the trained one.
    path = os.path.join(out, "safedqn_x.zip")
    model.save(path)
    loaded = SafeDQN.load(path)
    probe = np.stack([env.observation_space.sample() for _ in range(256)])
    assert (loaded.predict(probe, deterministic=True)[0] == model.predict(probe, deterministic=True)[0]).all()
    print(f"\nsaved and reloaded {path}: identical actions on 256 probe observations")

    # 5. One episode, drawn with the safety value V_safety(x) of every decision along the trail.
    env = FreeFlightEnv(n_routes=10, **settings.eval_env_kwargs)
    obs, _ = env.reset(seed=scenarios[0][0], options=scenarios[0][1])
    safety_values = []
    while True:
        explanation = model.explain(obs)
        obs, _, terminated, truncated, info = env.step(explanation.action)
        safety_values += [explanation.safety_value] * info["env_steps"]
        if terminated or truncated:
            break
    outcome = "goal reached" if info["is_success"] else "collision" if info["is_collision"] else "max steps"
    fig, ax = plt.subplots(figsize=(7, 6))
    draw_airspace(ax, env, trail_values=np.array([safety_values[0], *safety_values]), trail_label="safety value V_safety(x)")
    ax.set_title(f"SafeDQN-X, scenario {scenarios[0][0]} (10 routes): {outcome} after {info['episode_env_steps']} env steps")
    figure_path = os.path.join(out, "safedqn_x_episode.png")
    fig.savefig(figure_path, dpi=100, bbox_inches="tight")
    print(f"wrote {figure_path}")


def parse_args(argv: list[str] | None = None) -> tuple[argparse.Namespace, TrainingSettings]:
    """The command line's options and the settings of its recipe; an argparse error for an unknown recipe
    (naming the file's recipes) or a budget below 1.

    :param argv: the arguments (default: the command line).
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recipe", default=DEFAULT_RECIPE, help="a recipe of the hyperparameter file (default: %(default)s)")
    parser.add_argument("--hyperparams", default=None, help="another file in its format (default: hyperparams/safedqn.yml)")
    parser.add_argument(
        "--timesteps",
        type=int,
        default=None,
        help=f"training transitions, all envs together (default: {DEMO_TIMESTEPS:,} for the default recipe, "
        "another recipe's n_timesteps, the budget its schedules were tuned for)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="demo_output")
    args = parser.parse_args(argv)
    try:
        settings = load_settings("safedqn", path=args.hyperparams, recipe=args.recipe)
    except ValueError as error:
        parser.error(f"--recipe {args.recipe}: {error}")
    if args.timesteps is None:
        args.timesteps = DEMO_TIMESTEPS if args.recipe == DEFAULT_RECIPE else settings.n_timesteps
    if args.timesteps < 1:
        parser.error(f"--timesteps must be at least 1, got {args.timesteps}")
    return args, settings


if __name__ == "__main__":
    args, settings = parse_args()
    main(args.timesteps, args.seed, args.out, settings)
