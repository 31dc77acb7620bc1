"""``python -m experiments.paper``: ``python -m experiments paper`` under the name its results cite."""

from experiments.command import alias

if __name__ == "__main__":
    alias("paper")
