"""``python -m experiments.threshold_rules``: ``python -m experiments threshold_rules`` under the name its results cite."""

from experiments.command import alias

if __name__ == "__main__":
    alias("threshold_rules")
