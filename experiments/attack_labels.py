"""``python -m experiments.attack_labels``: ``python -m experiments attack_labels`` under the name its results cite."""

from experiments.command import alias

if __name__ == "__main__":
    alias("attack_labels")
