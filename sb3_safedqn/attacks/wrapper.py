"""VecAttack: an SB3 VecEnvWrapper that perturbs what the model sees, never the env's true state."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecFrameStack, VecNormalize
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

from sb3_safedqn._checks import check_integer
from sb3_safedqn.attacks.perturbations import Perturbation
from sb3_safedqn.attacks.scores import ScoreAdapter, find_adapter
from sb3_safedqn.attacks.timing import Always, Timing

TARGET_LABELS = ("model", "scores", "safety")


@dataclass
class AttackStats:
    """Decisions the model made under the wrapper, how many were attacked, and the same per finished episode."""

    decisions: int = 0
    attacks: int = 0
    episode_decisions: list[int] = field(default_factory=list)
    episode_attacks: list[int] = field(default_factory=list)

    @property
    def frequency(self) -> float:
        """Attacked decisions / decisions (0 before any decision)."""
        return self.attacks / self.decisions if self.decisions else 0.0

    @property
    def episode_frequency(self) -> np.ndarray:
        decisions = np.asarray(self.episode_decisions, dtype=float)
        return np.divide(self.episode_attacks, decisions, out=np.zeros_like(decisions), where=decisions > 0)


class VecAttack(VecEnvWrapper):
    """Perturb the observations that ``reset`` and ``step`` return (and the terminal observations in
    ``infos``) before the model sees them.

    Place it outermost, over ``VecNormalize`` or ``VecFrameStack``, so that it perturbs exactly what
    the model sees and ``epsilon`` is in those units; the bounds it clips to are the model-side
    bounds (through ``VecNormalize``'s normalisation and clipping, and ``VecFrameStack``'s stacking).

    Each step's ``info["attack"] = {"attacked": bool, "preference": float}`` describes the
    observation the model acted on to choose that step's action. Timing is decided separately for
    each env, on the *targeted* scores of the clean observation; gradients are computed only for
    the attacked ones.

    What it never changes: the env's state (only the returned copies of observations are perturbed),
    the model's parameters and their ``.grad`` (the gradient is taken with respect to the observation
    alone), and the model's training mode (it scores in evaluation mode and restores the mode after).

    :param venv: the env to attack (a VecEnv).
    :param model: the model under attack (DQN, QR-DQN, PPO, A2C, TRPO, MaskablePPO, SafeDQN, or
        one added with :func:`~sb3_safedqn.attacks.register_scores`).
    :param perturbation: :class:`~sb3_safedqn.attacks.FGSM` or :class:`~sb3_safedqn.attacks.PGD`.
    :param timing: :class:`~sb3_safedqn.attacks.Always` (default), ``Uniform`` or ``StrategicallyTimed``.
    :param target: ``"total"`` for every model; ``"goal"`` or ``"safety"`` for SafeDQN's heads.
    :param label: the action the untargeted loss pushes away from: ``"model"`` (default, the
        model's own clean action), ``"scores"`` (argmax of the targeted scores, as the paper
        wrote its J^g) or ``"safety"`` (argmax of the clean safety scores whatever the target, the
        label of the paper's goal-oriented attack; a model with a safety head only).
    :param seed: seed of the uniform timing and of PGD's random starts.
    :param indices: the rows (sub-envs) the attack may perturb: env indices, or a boolean mask with
        one entry per row; None (default) for every row. The other rows always see clean
        observations, so with a VecEnv that gives each agent of a multi-agent env a row this
        attacks chosen agents only (for instance one compromised aircraft per airspace). The
        timing is still decided for every row; ``stats`` counts the decisions of the chosen rows.
    """

    def __init__(
        self,
        venv: VecEnv,
        model: BaseAlgorithm,
        perturbation: Perturbation,
        timing: Timing | None = None,
        target: str = "total",
        label: str = "model",
        seed: int | None = None,
        indices: Sequence[int] | np.ndarray | None = None,
    ) -> None:
        if not isinstance(venv, VecEnv):
            raise TypeError(
                f"VecAttack wraps an SB3 VecEnv, got {type(venv).__name__}. Make one from a Gymnasium env with "
                "DummyVecEnv([lambda: env]) (from stable_baselines3.common.vec_env), or make_vec_env(env_id, n_envs)."
            )
        if seed is not None:
            seed = check_integer(seed, "seed", minimum=0)
        super().__init__(venv)
        if not isinstance(perturbation, Perturbation):
            raise TypeError(f"perturbation must be an FGSM or PGD instance, got {perturbation!r}")
        timing = Always() if timing is None else timing
        if not isinstance(timing, Timing):
            raise TypeError(f"timing must be Always(), Uniform(f) or StrategicallyTimed(beta), got {timing!r}")
        if not isinstance(self.observation_space, spaces.Box):
            raise TypeError(f"VecAttack perturbs Box observations; got {self.observation_space}")
        self.adapter: ScoreAdapter = find_adapter(model)
        perturbation.bind(model)
        if target not in self.adapter.targets:
            raise ValueError(
                f"target {target!r} is not available for {type(model).__name__}; its targets: {list(self.adapter.targets)} "
                "('goal' and 'safety' need a multi-head model such as SafeDQN)"
            )
        timing.check_actions(int(cast(spaces.Discrete, model.action_space).n))  # the score adapters' models act discretely
        if label not in TARGET_LABELS:
            raise ValueError(f"label must be one of {TARGET_LABELS}, got {label!r}")
        if label == "safety" and "safety" not in self.adapter.targets:
            raise ValueError(f"label 'safety' needs a model with a safety head such as SafeDQN, got {type(model).__name__}")
        if model.action_space != venv.action_space:
            raise ValueError(f"the model acts in {model.action_space}, the env takes {venv.action_space}")
        if model.observation_space.shape != self.observation_space.shape:
            raise ValueError(
                f"the model expects observations of shape {model.observation_space.shape}, "
                f"the env gives {self.observation_space.shape}"
            )
        self.model, self.perturbation, self.timing, self.target, self.label = model, perturbation, timing, target, label
        self.rng = np.random.default_rng(seed)
        self.torch_generator = th.Generator(device=model.device).manual_seed(int(self.rng.integers(2**62)))
        self.stats = AttackStats()
        #: The rows the attack may perturb (a boolean mask, one entry per row).
        self.attackable = _row_mask(indices, self.num_envs)
        self._action_masks: np.ndarray | None = None
        self._static_bounds: tuple[th.Tensor, th.Tensor] | None = None
        self._normalizes_below = _has_normalization(venv)
        # What the model acted on at the last reset/step: reported in the next step's infos.
        self._pending_attacked = np.zeros(self.num_envs, dtype=bool)
        self._pending_preference = np.zeros(self.num_envs, dtype=np.float64)
        self._returned: tuple[np.ndarray | None, np.ndarray | None] = (None, None)
        self._returned_terminal = np.empty((0, *self.observation_space.shape))
        self._episode_decisions = np.zeros(self.num_envs, dtype=int)
        self._episode_attacks = np.zeros(self.num_envs, dtype=int)

    # ------------------------------------------------------------------ VecEnv API
    def reset(self) -> VecEnvObs:
        obs = cast(np.ndarray, self.venv.reset())  # Box observations (checked in __init__)
        self._episode_decisions[:] = 0
        self._episode_attacks[:] = 0
        return self._attack_returned(obs)

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        obs = cast(np.ndarray, obs)  # Box observations (checked in __init__)
        attacked, preference = self._pending_attacked, self._pending_preference
        for info, was_attacked, value in zip(infos, attacked.tolist(), preference.tolist(), strict=True):
            info["attack"] = {"attacked": was_attacked, "preference": value}
        self.stats.decisions += int(self.attackable.sum())
        self.stats.attacks += int(attacked.sum())
        self._episode_decisions += 1
        self._episode_attacks += attacked
        done = np.flatnonzero(dones)
        counted = done[self.attackable[done]]
        if len(counted):
            self.stats.episode_decisions.extend(self._episode_decisions[counted].tolist())
            self.stats.episode_attacks.extend(self._episode_attacks[counted].tolist())
        if len(done):
            self._episode_decisions[done] = self._episode_attacks[done] = 0
        # A terminal observation is not acted on, so it is not a decision, but a model trained
        # under attack bootstraps from it: it gets the same treatment as any observation, in the
        # same batch as the next observations (one forward pass for both).
        with_terminal = [i for i in done if infos[i].get("terminal_observation") is not None]
        if not with_terminal:
            return self._attack_returned(obs), rewards, dones, infos
        terminal = np.stack([infos[i]["terminal_observation"] for i in with_terminal])
        adversarial = self._attack_returned(
            np.concatenate([obs, terminal.astype(obs.dtype, copy=False)]), np.concatenate([self.rows, with_terminal])
        )
        for row, i in enumerate(with_terminal):
            infos[i]["terminal_observation"] = self._returned_terminal[row]
        return adversarial, rewards, dones, infos

    @property
    def rows(self) -> np.ndarray:
        """Every row's env index, 0 .. num_envs - 1."""
        return np.arange(self.num_envs)

    def _attack_returned(self, obs: np.ndarray, env_indices: np.ndarray | None = None) -> np.ndarray:
        # The batch the model acts on next (its first num_envs rows; terminal observations may
        # follow, with the env indices they came from): keep what model_actions can reuse.
        n = self.num_envs
        adversarial, attacked, preference, clean_actions = self._attack(obs, self._eligible(obs, env_indices))
        self._pending_attacked, self._pending_preference = attacked[:n], preference[:n]
        self._returned_terminal = adversarial[n:]
        self._returned = (adversarial[:n], None if clean_actions is None else clean_actions[:n])
        return self._returned[0]

    def model_actions(self, observation: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """The attacked model's actions on ``observation``, as ``model.predict`` gives them.

        When ``observation`` is the batch this wrapper last returned and ``deterministic`` is
        True, the decisions it already computed on the clean observations are reused for the
        rows it did not attack, and the model is run on the attacked rows only. This makes
        VecAttack a :class:`~sb3_safedqn.evaluation.CleanDecisions`: evaluation
        (:func:`~sb3_safedqn.evaluation.evaluate_safety`) calls it, so that a rarely-firing
        attack costs little more than clean evaluation.

        :param observation: a batch of observations, one per env.
        :param deterministic: passed to ``model.predict``; only deterministic decisions are reused.
        """
        returned, clean_actions = self._returned
        if observation is not returned or clean_actions is None or not deterministic:
            return self.model.predict(observation, deterministic=deterministic)[0]
        actions = clean_actions.copy()
        rows = np.flatnonzero(self._pending_attacked)
        if len(rows):
            actions[rows] = self.model.predict(observation[rows], deterministic=True)[0]
        return actions

    def reset_stats(self) -> None:
        """Clear the attack statistics."""
        self.stats = AttackStats()
        self._episode_decisions[:] = 0
        self._episode_attacks[:] = 0

    # ------------------------------------------------------------------ the attack
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-feature bounds of the observations the model sees (may be infinite)."""
        return _model_side_bounds(self.venv)

    def _bound_tensors(self) -> tuple[th.Tensor, th.Tensor]:
        # Static unless a VecNormalize below keeps updating its statistics.
        if self._static_bounds is not None:
            return self._static_bounds
        low, high = (th.as_tensor(b, dtype=th.float32, device=self.model.device) for b in self.bounds())
        if not self._normalizes_below:
            self._static_bounds = (low, high)
        return low, high

    def scores(self, obs: th.Tensor) -> th.Tensor:
        """Differentiable targeted scores of a float observation batch."""
        return self.adapter.scores(self.model, obs, self.target, self._action_masks)

    def attack(
        self, obs: np.ndarray, env_indices: Sequence[int] | np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Perturb a batch of observations where the timing says so (and only those of attackable rows).

        :param obs: a batch of observations.
        :param env_indices: the row each observation belongs to; needed only when the attack is
            limited to some rows (``indices``) and ``obs`` is not one observation per row, in row order.
        :return: (observations the model sees, attacked mask, preference p(x) of each observation)
        """
        obs = np.asarray(obs)
        return self._attack(obs, self._eligible(obs, None if env_indices is None else np.asarray(env_indices)))[:3]

    def _eligible(self, obs: np.ndarray, env_indices: np.ndarray | None) -> np.ndarray | None:
        """Which observations of a batch the attack may perturb (None: all of them)."""
        if self.attackable.all():
            return None
        if env_indices is None:
            if len(obs) != self.num_envs:
                raise ValueError(
                    f"this attack perturbs some rows only: a batch of {len(obs)} observations (not one per row, "
                    f"{self.num_envs}) needs env_indices, the row of each observation"
                )
            return self.attackable
        if env_indices.shape != (len(obs),) or not np.issubdtype(env_indices.dtype, np.integer):
            raise ValueError(f"env_indices must be {len(obs)} ints (one per observation), got {env_indices!r}")
        if len(env_indices) and (env_indices.min() < 0 or env_indices.max() >= self.num_envs):
            raise ValueError(f"env_indices must lie in 0..{self.num_envs - 1}, got {env_indices.tolist()}")
        return self.attackable[env_indices]

    def _attack(
        self, obs: np.ndarray, eligible: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        # Also returns the model's deterministic actions on the clean observations when they are
        # known exactly as model.predict would give them (not with action masks, which predict does not see).
        policy = self.model.policy
        if not policy.training:
            return self._attack_in_eval_mode(obs, eligible)
        # The scores are the model's acting ones (no dropout, batch-norm statistics frozen), and the
        # mode is put back after: a model trained under attack keeps the mode its training loop set.
        policy.set_training_mode(False)
        try:
            return self._attack_in_eval_mode(obs, eligible)
        finally:
            policy.set_training_mode(True)

    def _attack_in_eval_mode(
        self, obs: np.ndarray, eligible: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        obs = np.asarray(obs)
        self._action_masks = self._fetch_action_masks(len(obs))
        clean = th.as_tensor(obs, dtype=th.float32, device=self.model.device)
        with th.no_grad():
            clean_scores, clean_actions = self.adapter.clean_scores_and_actions(
                self.model, clean, self.target, self._action_masks
            )
            preference = self.timing.preference(clean_scores).cpu().numpy()
        attacked = np.asarray(self.timing.attack_mask(preference, self.rng), dtype=bool)
        if eligible is not None:
            attacked &= eligible
        reusable = None
        if clean_actions is not None and self._action_masks is None:
            reusable = clean_actions.cpu().numpy().reshape(len(obs), *cast("tuple[int, ...]", self.action_space.shape))
        if not attacked.any() or self.perturbation.epsilon == 0:
            return obs, attacked, preference, reusable
        rows = np.flatnonzero(attacked)
        labels = self._labels(clean, clean_scores, clean_actions, rows)
        low, high = self._bound_tensors()
        masks = self._action_masks
        subset_masks = masks[rows] if masks is not None else None

        def scores_of(x: th.Tensor) -> th.Tensor:
            return self.adapter.scores(self.model, x, self.target, subset_masks)

        perturbed = self.perturbation.perturb(scores_of, clean[rows], labels, low, high, self.torch_generator)
        adversarial = obs.copy()
        adversarial[rows] = _to_dtype(perturbed.detach().cpu().numpy(), obs[rows])
        return adversarial, attacked, preference, reusable

    def _labels(
        self, clean: th.Tensor, clean_scores: th.Tensor, clean_actions: th.Tensor | None, rows: np.ndarray
    ) -> th.Tensor:
        index = th.as_tensor(rows, device=clean.device)
        if self.perturbation.targeted:
            # The least-preferred action among the valid ones.
            return clean_scores[index].masked_fill(clean_scores[index] <= -1e7, float("inf")).argmin(dim=-1)
        if self.label == "scores":
            return clean_scores[index].argmax(dim=-1)
        if self.label == "safety":
            masks = self._action_masks[rows] if self._action_masks is not None else None
            with th.no_grad():
                return self.adapter.scores(self.model, clean[index], "safety", masks).argmax(dim=-1)
        if clean_actions is not None:
            return clean_actions[index].reshape(-1).long()
        masks = self._action_masks[rows] if self._action_masks is not None else None
        with th.no_grad():
            if self.adapter.clean_actions is not None:
                actions = self.adapter.clean_actions(self.model, clean[index], masks)
            else:
                actions = self.model.policy._predict(clean[index], deterministic=True)
        return actions.reshape(-1).long()

    def _fetch_action_masks(self, n: int) -> np.ndarray | None:
        if not self.adapter.uses_action_masks:
            return None
        try:
            masks = np.stack(self.venv.env_method("action_masks"))
        except AttributeError:
            return None
        if n == len(masks):
            return masks
        if n > len(masks):  # terminal observations after the envs' rows: their masks went with the reset
            return np.concatenate([masks, np.ones((n - len(masks), *masks.shape[1:]), dtype=masks.dtype)])
        return None


def _row_mask(indices: Sequence[int] | np.ndarray | None, n: int) -> np.ndarray:
    """The boolean mask of the rows named by ``indices`` (env indices or a mask); every row for None."""
    mask = np.zeros(n, dtype=bool)
    if indices is None:
        mask[:] = True
        return mask
    array = np.asarray(indices)
    if array.dtype == bool:
        if array.shape != (n,):
            raise ValueError(f"indices as a boolean mask must have one entry per row ({n}), got shape {array.shape}")
        mask[:] = array
    elif array.ndim == 1 and (np.issubdtype(array.dtype, np.integer) or len(array) == 0):
        array = array.astype(np.int64)
        if len(array) and (array.min() < 0 or array.max() >= n):
            raise ValueError(f"indices must be env indices in 0..{n - 1}, got {array.tolist()}")
        mask[array] = True
    else:
        raise ValueError(f"indices must be env indices (ints in 0..{n - 1}) or a boolean mask of {n} rows, got {indices!r}")
    if not mask.any():
        raise ValueError("indices names no row: the attack would never fire; pass None to attack every row")
    return mask


def _to_dtype(perturbed: np.ndarray, clean: np.ndarray) -> np.ndarray:
    """Back to the observation's dtype; integer observations move by whole units towards the clean value."""
    if np.issubdtype(clean.dtype, np.integer):
        return (clean + np.trunc(perturbed - clean)).astype(clean.dtype)
    return perturbed.astype(clean.dtype)


def _has_normalization(venv: VecEnv) -> bool:
    env: Any = venv
    while isinstance(env, VecEnvWrapper):
        if isinstance(env, VecNormalize) and env.norm_obs:
            return True
        env = env.venv
    return False


def _model_side_bounds(venv: VecEnv) -> tuple[np.ndarray, np.ndarray]:
    """The observation bounds after every wrapper between the base env and the attack."""
    chain = []
    env: Any = venv
    while isinstance(env, VecEnvWrapper):
        chain.append(env)
        env = env.venv
    space = env.observation_space
    low, high = np.asarray(space.low, dtype=np.float64), np.asarray(space.high, dtype=np.float64)
    for wrapper in reversed(chain):  # inner to outer
        if isinstance(wrapper, VecNormalize) and wrapper.norm_obs:
            obs_rms = cast(RunningMeanStd, wrapper.obs_rms)  # Box observations: one RunningMeanStd
            scale = np.sqrt(obs_rms.var + wrapper.epsilon)
            low = np.clip((low - obs_rms.mean) / scale, -wrapper.clip_obs, wrapper.clip_obs)
            high = np.clip((high - obs_rms.mean) / scale, -wrapper.clip_obs, wrapper.clip_obs)
        elif isinstance(wrapper, VecFrameStack):
            axis = wrapper.stacked_obs.repeat_axis
            low, high = (
                np.repeat(low, wrapper.stacked_obs.n_stack, axis=axis),
                np.repeat(high, wrapper.stacked_obs.n_stack, axis=axis),
            )
        elif isinstance(wrapper.observation_space, spaces.Box) and wrapper.observation_space.shape != low.shape:
            low, high = wrapper.observation_space.low.astype(np.float64), wrapper.observation_space.high.astype(np.float64)
    return low, high
