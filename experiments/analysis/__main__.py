"""``python -m experiments.analysis``: ``python -m experiments analysis`` (the claims) under the name its results cite."""

from experiments.command import alias

if __name__ == "__main__":
    alias("analysis")
