"""Defences against observation attacks: robust training (SA-DQN's regulariser, extended to SafeDQN's
threshold rule, and adversarial training), robust fine-tuning, ``RobustDQN``, certification by IBP or
CROWN bounds, and SafeDQN's worst-case safety rule.

    from sb3_safedqn import SafeDQN, RobustDQN
    from sb3_safedqn.robust import SARegularizer, AdversarialTraining, WorstCaseSafety, certify
    model = SafeDQN("MlpPolicy", env, robust=SARegularizer(0.03)).learn(100_000)
    model = SafeDQN.load("natural.zip", env=env).fine_tune(100_000, robust=SARegularizer(0.01, solver="crown-ibp"))
    certified = certify(model, observations, epsilon=0.03, method="crown")
    model.robust_selection = 0.01  # act by the worst case of the safety head over the 0.01-ball

See docs/robustness.md.
"""

from sb3_safedqn.robust.adaptive import ViolationPGD
from sb3_safedqn.robust.adversarial import AdversarialTraining
from sb3_safedqn.robust.bounds import BOUND_METHODS, Interval, NetworkBounds, PairBounds, observation_box
from sb3_safedqn.robust.certify import certify
from sb3_safedqn.robust.decision import VIOLATION_PARTS, CleanDecision, DecisionBounds, margin_bounds
from sb3_safedqn.robust.regularizers import RAMPS, SOLVERS, RobustBatch, RobustTraining, SARegularizer, violation_pgd
from sb3_safedqn.robust.robust_dqn import RobustDQN
from sb3_safedqn.robust.selection import WorstCaseDecision, WorstCaseSafety

__all__ = [
    "BOUND_METHODS",
    "RAMPS",
    "SOLVERS",
    "VIOLATION_PARTS",
    "AdversarialTraining",
    "CleanDecision",
    "DecisionBounds",
    "Interval",
    "NetworkBounds",
    "PairBounds",
    "RobustBatch",
    "RobustDQN",
    "RobustTraining",
    "SARegularizer",
    "ViolationPGD",
    "WorstCaseDecision",
    "WorstCaseSafety",
    "certify",
    "margin_bounds",
    "observation_box",
    "violation_pgd",
]
