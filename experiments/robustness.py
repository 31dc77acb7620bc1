"""``python -m experiments.robustness``: ``python -m experiments robustness`` under the name its results cite."""

from experiments.command import alias

if __name__ == "__main__":
    alias("robustness")
