"""The training settings, in rl-zoo3's YAML format, shipped with the package.

``safedqn.yml`` holds them, keyed by env id; ``dqn.yml`` and ``robustdqn.yml`` are the same file
(DQN, SafeDQN and RobustDQN train with the same settings). ``python -m sb3_safedqn.zoo train`` reads
them by default, and the repository's experiments read the same files. They are package data, read
through :mod:`importlib.resources`, so an installed wheel finds them as a source checkout does (the
checkout's top-level ``hyperparams/`` is a link to this folder).
"""

from __future__ import annotations

import sys
from importlib import resources

if sys.version_info >= (3, 11):
    from importlib.resources.abc import Traversable
else:  # Python 3.10 has it in importlib.abc only
    from importlib.abc import Traversable


def folder() -> Traversable:
    """The folder of the YAML files."""
    return resources.files(__name__)


def available() -> list[str]:
    """The algorithms that have a file here (``"safedqn"``, ``"dqn"``, ...)."""
    return sorted(entry.name.removesuffix(".yml") for entry in folder().iterdir() if entry.name.endswith(".yml"))


def file(algorithm: str) -> Traversable:
    """``<algorithm>.yml`` (case-insensitive), which may not exist: check ``is_file()``."""
    return folder() / f"{algorithm.lower()}.yml"
