"""``python -m experiments.path_length``: ``python -m experiments path_length`` under the name its results cite."""

from experiments.command import alias

if __name__ == "__main__":
    alias("path_length")
