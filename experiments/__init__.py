"""The experiments: the paper pipeline and the studies, on one runner (``python -m experiments.paper``).

Run from the repository root. The training settings are ``hyperparams/*.yml`` (rl-zoo3's format),
read by :mod:`experiments.settings`; jobs are the specs of :mod:`experiments.specs`, run by the
backends of :mod:`experiments.runner`. See docs/reproduction.md.
"""
