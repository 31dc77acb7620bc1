"""``python -m experiments.networks``: ``python -m experiments networks`` under the name its results cite."""

from experiments.command import alias

if __name__ == "__main__":
    alias("networks")
