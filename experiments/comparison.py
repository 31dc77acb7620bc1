"""``python -m experiments.comparison``: ``python -m experiments comparison`` under the name its results cite."""

from experiments.command import alias

if __name__ == "__main__":
    alias("comparison")
