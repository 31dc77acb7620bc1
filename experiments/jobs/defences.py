"""Robust training as JSON data, so that a job spec can carry it: the one mapping to ``sb3_safedqn.robust``.

``robust`` in a spec's hyperparameters is None (no defence) or one of:

* ``{"defence": "adversarial", "epsilon": 0.03, "perturbation": "pgd", "steps": 5, "probability": 0.5,
  "target": "total", "epsilon_schedule": None}``: :class:`sb3_safedqn.robust.AdversarialTraining` with
  ``PGD(epsilon, steps=steps)`` (or ``FGSM(epsilon)`` for ``"perturbation": "fgsm"``, which takes no
  ``steps``);
* ``{"defence": "sa", "epsilon": 0.03, "kappa": 0.1, "solver": "ibp", "pgd_steps": 10,
  "epsilon_schedule": [0.25, 0.9], "weight": 0.005, "beta": [1.0, 0.0], "fraction": 1.0}``:
  :class:`sb3_safedqn.robust.SARegularizer` (``"solver": "crown-ibp"`` with ``beta`` is SA-DQN's CROWN-IBP
  mixture; ``fraction`` the share of each batch it bounds; ``"violation": "safety"`` bounds only the
  chosen action's margin to the safety threshold).

Both take ``"epsilon_ramp"`` (``"linear"`` or ``"smoothed"``, the ramp's shape).

Every key but ``defence`` and ``epsilon`` is optional and takes the library's default; an
``epsilon_schedule`` is None, a fraction or a ``[start, end]`` pair, as the library takes it.
"""

from __future__ import annotations

from typing import Any

from sb3_safedqn.attacks import FGSM, PGD, Perturbation
from sb3_safedqn.robust import AdversarialTraining, SARegularizer

DEFENCES = ("adversarial", "sa")
_ADVERSARIAL_KEYS = ("perturbation", "steps", "probability", "target", "epsilon_schedule", "epsilon_ramp")
_SA_KEYS = ("kappa", "solver", "pgd_steps", "epsilon_schedule", "weight", "beta", "fraction", "epsilon_ramp", "violation")


def _schedule(value: Any) -> Any:
    return tuple(value) if isinstance(value, list) else value


def build_robust(data: dict[str, Any] | None) -> Any:
    """The ``robust=`` object of SafeDQN / RobustDQN that the JSON form ``data`` describes (None for None).

    :raises ValueError: for an unknown defence, an unknown or missing key, or a bad value (the
        library's own checks).
    """
    if data is None:
        return None
    if not isinstance(data, dict):
        raise ValueError(f"robust must be None or a dict with a 'defence' key ({DEFENCES}), got {data!r}")
    options = dict(data)
    defence = options.pop("defence", None)
    if defence not in DEFENCES:
        raise ValueError(f"robust['defence'] must be one of {DEFENCES}, got {defence!r}")
    if "epsilon" not in options:
        raise ValueError(f"robust {data!r} needs an 'epsilon' (the l-inf budget)")
    epsilon = options.pop("epsilon")
    allowed = _ADVERSARIAL_KEYS if defence == "adversarial" else _SA_KEYS
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        keys = ["defence", "epsilon", *allowed]
        raise ValueError(f"robust defence {defence!r} has no keys {unknown}; its keys: {keys}")
    for key in ("epsilon_schedule", "beta"):
        if key in options:
            options[key] = _schedule(options[key])

    if defence == "sa":
        return SARegularizer(epsilon, **options)
    perturbation = options.pop("perturbation", "pgd")
    steps = options.pop("steps", None)
    if perturbation == "pgd":
        attack: Perturbation = PGD(epsilon) if steps is None else PGD(epsilon, steps=steps)
    elif perturbation == "fgsm":
        if steps is not None:
            raise ValueError(f"robust {data!r}: 'steps' is for perturbation 'pgd'; FGSM takes one step")
        attack = FGSM(epsilon)
    else:
        raise ValueError(f"robust['perturbation'] must be 'pgd' or 'fgsm', got {perturbation!r}")
    return AdversarialTraining(attack, **options)


def validate_robust(data: Any) -> None:
    """Check a spec's ``robust`` now, so that a bad one fails when the spec is made, not in the job."""
    build_robust(data)
