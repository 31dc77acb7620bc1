"""rl-zoo3 with SafeDQN: ``python -m sb3_safedqn.zoo train|enjoy|record_video|... [rl-zoo3's arguments]``.

rl-zoo3 is used as it is, not forked: SafeDQN is added to its algorithm tables (``ALGOS``, and
Optuna's ``HYPERPARAMS_SAMPLER`` and ``HYPERPARAMS_CONVERTER``) the way rl-zoo3's guide adds SBX,
and then rl-zoo3's own command runs. Envs come in through rl-zoo3's ``--gym-packages`` (for
FreeFlight: ``--gym-packages freeflight``); this package imports no env.

The hyperparameters are this package's ``<algo>.yml`` (:mod:`sb3_safedqn.hyperparams`, rl-zoo3's
format; the repository's experiments read the same file), unless ``-conf``/``--conf-file`` names
another: rl-zoo3 alone would look in its own package, which has no SafeDQN file (see
:func:`default_conf_file`). They ship with the package, so this works from an installed wheel too.

Requires the ``zoo`` extra: ``pip install "sb3-safedqn[zoo]"``. See docs/zoo.md.
"""

from __future__ import annotations

import importlib
from typing import Any

from sb3_safedqn import hyperparams
from sb3_safedqn.hyperparams import Traversable

#: The algorithms this package adds to rl-zoo3, by the name ``--algo`` takes: "package.module:Class".
#: A DQN subclass without a sampler of its own (in :data:`SAMPLERS`) tunes with rl-zoo3's DQN sampler.
ALGORITHMS: dict[str, str] = {
    "safedqn": "sb3_safedqn:SafeDQN",
    "robustdqn": "sb3_safedqn:RobustDQN",  # a DQN subclass: it tunes with DQN's sampler
}

#: Optuna samplers and converters for -optimize, by algorithm: "package.module:function".
SAMPLERS: dict[str, tuple[str, str]] = {
    "safedqn": (
        "sb3_safedqn.zoo.hyperparams_opt:sample_safedqn_params",
        "sb3_safedqn.zoo.hyperparams_opt:convert_safedqn_params",
    ),
}


def _load(path: str) -> Any:
    module, _, name = path.partition(":")
    return getattr(importlib.import_module(module), name)


def register() -> None:
    """Add :data:`ALGORITHMS` (and their Optuna samplers) to rl-zoo3's tables; safe to call again."""
    try:
        import rl_zoo3
        import rl_zoo3.hyperparams_opt as zoo_opt
    except ImportError as error:
        raise ImportError('sb3_safedqn.zoo needs rl-zoo3: pip install "sb3-safedqn[zoo]"') from error
    from stable_baselines3 import DQN

    for name, path in ALGORITHMS.items():
        cls = _load(path)
        # rl_zoo3.ALGOS is the one dict that rl_zoo3.train, .enjoy, .exp_manager and .record_video
        # imported by name, so adding to it (not rebinding it) reaches all of them.
        rl_zoo3.ALGOS[name] = cls
        if name in SAMPLERS:
            sampler, converter = (_load(path) for path in SAMPLERS[name])
        elif issubclass(cls, DQN):
            sampler, converter = zoo_opt.HYPERPARAMS_SAMPLER["dqn"], zoo_opt.HYPERPARAMS_CONVERTER["dqn"]
        else:
            continue
        zoo_opt.HYPERPARAMS_SAMPLER[name] = sampler
        zoo_opt.HYPERPARAMS_CONVERTER[name] = converter


def default_conf_file(algo: str) -> Traversable | None:
    """The hyperparameters ``train`` reads unless ``--conf-file`` is given: this package's
    ``<algo>.yml`` when it has one (``safedqn``, ``dqn``, ``robustdqn``); for another of rl-zoo3's own
    algorithms None, and rl-zoo3 reads its own file.

    :raises FileNotFoundError: for an algorithm of :data:`ALGORITHMS` whose file this installation
        lacks: rl-zoo3 has none for it either.
    """
    path = hyperparams.file(algo)
    if path.is_file():
        return path
    if algo in ALGORITHMS:
        raise FileNotFoundError(
            f"no hyperparameter file {path} for --algo {algo} (files there: {hyperparams.available() or 'none'}); "
            "pass -conf/--conf-file FILE (rl-zoo3's YAML format)"
        )
    return None
