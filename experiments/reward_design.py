"""``python -m experiments.reward_design``: ``python -m experiments reward_design`` under its module's name."""

from experiments.command import alias

if __name__ == "__main__":
    alias("reward_design")
