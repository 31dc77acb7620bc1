"""``python -m experiments.paper_settings``: ``python -m experiments paper_settings`` under the name its results cite."""

from experiments.command import alias

if __name__ == "__main__":
    alias("paper_settings")
