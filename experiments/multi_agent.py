"""``python -m experiments.multi_agent``: ``python -m experiments multi_agent`` under the name its results cite."""

from experiments.command import alias

if __name__ == "__main__":
    alias("multi_agent")
