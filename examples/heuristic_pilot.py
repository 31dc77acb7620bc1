"""Fly one FreeFlight episode with the hand-written pilot, print its outcome and draw the trajectory.

python examples/heuristic_pilot.py [--seed 0] [--routes 10] [--out demo_output/heuristic_pilot.png]
"""

import argparse
import os

import gymnasium as gym
import matplotlib

matplotlib.use("Agg")
import freeflight  # noqa: E402,F401  (registers freeflight/FreeFlight-v0)
import matplotlib.pyplot as plt  # noqa: E402
from freeflight.pilots import HeuristicPilot  # noqa: E402
from freeflight.rendering import draw_airspace  # noqa: E402


def main(seed: int, routes: int, out: str) -> None:
    # 1. The registered env: random 3-25 routes, the 3 nearest intruders, a decision every 5 env steps.
    env = gym.make("freeflight/FreeFlight-v0")
    pilot = HeuristicPilot()

    # 2. One episode. The seed fixes the scenario; options fix the route count for this episode.
    obs, info = env.reset(seed=seed, options={"n_routes": routes})
    score, conflict_steps = 0.0, 0
    while True:
        action, _ = pilot.predict(obs)
        obs, reward, terminated, truncated, info = env.step(action)
        score += reward
        conflict_steps += info["conflict_steps"]
        if terminated or truncated:
            break

    outcome = "goal reached" if info["is_success"] else "collision" if info["is_collision"] else "max steps reached"
    print(f"seed {seed}, {routes} routes: {outcome} after {info['episode_env_steps']} env steps")
    print(f"score {score:.4f}, env steps in conflict {conflict_steps}, final distance to goal {info['goal_distance']:.1f} px")

    # 3. The airspace at the end of the episode, with the ownship's trail.
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    fig, ax = plt.subplots(figsize=(6, 6))
    draw_airspace(ax, env.unwrapped)
    ax.set_title(f"Heuristic pilot, {routes} routes: {outcome}")
    fig.savefig(out, dpi=100, bbox_inches="tight")
    print(f"wrote {out}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--routes", type=int, default=10)
    parser.add_argument("--out", default="demo_output/heuristic_pilot.png")
    args = parser.parse_args()
    main(args.seed, args.routes, args.out)
