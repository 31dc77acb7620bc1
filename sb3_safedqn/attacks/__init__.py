"""Observation attacks on SB3 models: FGSM and PGD perturbations, timed always, uniformly or strategically.

    from sb3_safedqn.attacks import VecAttack, FGSM, StrategicallyTimed
    env = VecAttack(venv, model, FGSM(epsilon=0.03), timing=StrategicallyTimed(beta=0.005), target="safety")

See docs/attacks.md.
"""

from sb3_safedqn.attacks.perturbations import FGSM, PGD, Perturbation
from sb3_safedqn.attacks.scores import ScoreAdapter, find_adapter, register_scores, supported_models
from sb3_safedqn.attacks.timing import Always, StrategicallyTimed, Timing, Uniform, action_preference
from sb3_safedqn.attacks.wrapper import AttackStats, VecAttack

__all__ = [
    "FGSM",
    "PGD",
    "Always",
    "AttackStats",
    "Perturbation",
    "ScoreAdapter",
    "StrategicallyTimed",
    "Timing",
    "Uniform",
    "VecAttack",
    "action_preference",
    "find_adapter",
    "register_scores",
    "supported_models",
]
