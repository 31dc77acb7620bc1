"""``python -m experiments.ablation``: ``python -m experiments ablation`` under the name its results cite."""

from experiments.command import alias

if __name__ == "__main__":
    alias("ablation")
