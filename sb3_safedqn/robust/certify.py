"""certify: which decisions of a model provably survive every l-inf perturbation of a given size."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv

from sb3_safedqn._checks import check_real

# The attacks' own mapping of the bounds through the wrappers: certification and the attacks clip alike.
from sb3_safedqn.attacks.wrapper import _model_side_bounds
from sb3_safedqn.robust.bounds import observation_box
from sb3_safedqn.robust.crown import check_method
from sb3_safedqn.robust.decision import DecisionBounds

#: Relative widening of the ball that covers the float32 rounding of ``x + delta``: the bounds are
#: computed in float64 over the widened box.
WIDEN = 1e-6


def certify(
    model: Any,
    observations: np.ndarray,
    epsilon: float,
    env: VecEnv | None = None,
    decision: DecisionBounds | None = None,
    method: str = "ibp",
    part: str = "decision",
) -> np.ndarray:
    """Whether each observation's action is provably the same for every perturbation within ``epsilon``
    (or, with ``part="safety"``, provably safe: in the safety rule's safe set throughout the ball).

    The perturbations are the l-inf ball of radius ``epsilon`` around the observation, clipped to
    the bounds of the observations the model sees: the observation space's, or, with ``env``, those
    mapped through its ``VecNormalize`` / ``VecFrameStack`` (as :class:`~sb3_safedqn.attacks.VecAttack`
    clips). The action is the model's deterministic one (for a SafeDQN, the safety rule's, with the
    threshold bounded too: docs/robustness.md). Sound: a certified decision cannot be flipped by
    any attack in the ball, for the float32 network the model acts with: the violation is bounded
    (in float64, over a box widened by :data:`WIDEN`) for the network as float32 computes it, with
    every layer's rounding, per unit and from the magnitudes the bounds allow, inside the bounds
    (``rounding=True``), and must lie below minus twice what the heads' own arithmetic can add
    (:meth:`~sb3_safedqn.robust.NetworkBounds.decision_error`) and the float64 bound's rounding. So
    large hidden units that cancel cannot round a certified action into another. Not complete: an
    uncertified decision may still be robust.

    :param model: a DQN (or RobustDQN, or another DQN subclass with an MLP ``q_net``) or a SafeDQN.
    :param observations: a batch (batch, *obs_shape), or one observation, in the units the model sees.
    :param epsilon: the l-inf radius, >= 0.
    :param env: the VecEnv whose bounds (after its wrappers) clip the ball; default the model's observation space.
    :param decision: reuse the model's :class:`~sb3_safedqn.robust.DecisionBounds` (built otherwise).
    :param method: ``"ibp"`` (interval bounds) or ``"crown"`` (backward linear relaxations intersected
        with IBP's: never looser, and costlier); ``"crown-ibp"`` is accepted too.
    :param part: ``"decision"`` (the action cannot change) or, for a SafeDQN, ``"safety"`` (the action
        cannot leave the safe set, whatever the goal head does among the safe actions: a weaker claim,
        and the one that bounds what an attack can do to safety).
    :return: a bool array, one entry per observation.
    :raises ValueError: for a non-Discrete action space, an unsupported network (CNN, Dict
        observations, a non-monotone activation), a callable safety threshold, or observations of
        the wrong shape or with non-finite values.
    """
    epsilon = check_real(epsilon, "epsilon", low=0.0, meaning="an l-inf radius")
    check_method(method)
    decision = DecisionBounds(model) if decision is None else decision
    decision.check_part(part)
    space = model.observation_space
    assert isinstance(space, spaces.Box)  # DecisionBounds checked it
    obs = np.asarray(observations)
    single = obs.shape == space.shape
    if single:
        obs = obs[None]
    if obs.shape[1:] != space.shape:
        raise ValueError(f"observations must have shape (batch, *{space.shape}) or {space.shape}, got {obs.shape}")
    if not np.issubdtype(obs.dtype, np.number) or not np.isfinite(obs).all():
        raise ValueError("observations must be finite numbers: a NaN or infinite observation has no ball to certify")
    low, high = _model_side_bounds(env) if env is not None else (space.low, space.high)
    device = model.device
    obs32 = th.as_tensor(obs, dtype=th.float32, device=device)
    policy = model.policy
    was_training = policy.training
    policy.set_training_mode(False)
    try:
        with th.no_grad():
            clean = decision.decide(obs32)
            low64, high64 = (th.as_tensor(np.asarray(b, np.float64), device=device) for b in (low, high))
            box = observation_box(obs32.double(), epsilon, low64, high64, widen=WIDEN)
            violation = decision.violation_bound(box, clean, dtype=th.float64, method=method, rounding=True, part=part)
            network = decision.network
            slack = 2 * network.decision_error(box.lower, box.upper, decision.threshold_offset)
            certified = violation < -(slack + 2 * network.bound_error(box.lower, box.upper))
    finally:
        policy.set_training_mode(was_training)
    return certified.cpu().numpy()
