"""Defences against observation attacks: robust training (SA-DQN's regulariser, extended to SafeDQN's
threshold rule, and adversarial training), ``RobustDQN``, and certification by IBP or CROWN bounds.

    from sb3_safedqn import SafeDQN, RobustDQN
    from sb3_safedqn.robust import SARegularizer, AdversarialTraining, certify
    model = SafeDQN("MlpPolicy", env, robust=SARegularizer(0.03, solver="crown-ibp")).learn(100_000)
    certified = certify(model, observations, epsilon=0.03, method="crown")

See docs/robustness.md.
"""

from sb3_safedqn.robust.adversarial import AdversarialTraining
from sb3_safedqn.robust.bounds import BOUND_METHODS, Interval, NetworkBounds, PairBounds, observation_box
from sb3_safedqn.robust.certify import certify
from sb3_safedqn.robust.decision import CleanDecision, DecisionBounds, margin_bounds
from sb3_safedqn.robust.regularizers import RAMPS, SOLVERS, RobustBatch, RobustTraining, SARegularizer, violation_pgd
from sb3_safedqn.robust.robust_dqn import RobustDQN

__all__ = [
    "BOUND_METHODS",
    "RAMPS",
    "SOLVERS",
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
    "certify",
    "margin_bounds",
    "observation_box",
    "violation_pgd",
]
