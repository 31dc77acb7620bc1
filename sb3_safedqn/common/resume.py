"""Lossless resume for SB3's off-policy algorithms: a checkpoint taken at any step continues as if never interrupted.

SB3's ``collect_rollouts`` calls the callbacks (so ``CheckpointCallback`` saves) right after
``env.step``, before it stores the transition, runs ``_on_step`` (the target-network update phase
and the exploration rate), counts the episodes that ended, and, at the end of a rollout, before
``learn`` trains. A model saved there and continued with ``learn(remaining, reset_num_timesteps=False)``
would lose that transition, run one step behind in the target-update phase, skip one training call
and start a fresh rollout (shifting the training phase).

:class:`ResumableOffPolicy` finishes every step's bookkeeping before the callbacks run (a first
callback does what SB3 would do after them; SB3's own calls are then skipped), and records what is
still pending at that point: the episodes that ended at this step, the training due at the end of a
complete rollout, or the steps already collected in an incomplete one. A ``learn(...,
reset_num_timesteps=False)`` completes them first. The same holds when a callback stops training
and ``learn`` is called again.

What cannot be restored this way is the env's state and the global random number generators:
see "Save, load and resume" in docs/safedqn.md.
"""

from __future__ import annotations

import sys
from typing import Any, cast

import numpy as np
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.type_aliases import MaybeCallback, RolloutReturn, TrainFreq, TrainFrequencyUnit
from stable_baselines3.common.utils import should_collect_more_steps
from stable_baselines3.common.vec_env import VecEnv

from sb3_safedqn.common.dqn_arguments import check_learn_budget
from sb3_safedqn.common.progress import ProgressLines


def continuation_seed(seed: int, timesteps: int) -> int:
    """A seed for the env of a seeded run that goes on at ``timesteps`` transitions (resumed, or switched
    to another env), derived from both with NumPy's ``SeedSequence``.

    ``seed + timesteps`` would seed the env's scenarios with the very seeds a user evaluates on (a run
    resumed at 200,000 transitions would train on scenarios 200000+); this one falls anywhere in
    [0, 2**31), a function of the run's seed and where it goes on.

    :param seed: the run's seed.
    :param timesteps: its transition count.
    """
    return int(np.random.SeedSequence([seed, timesteps]).generate_state(1, np.uint32)[0] >> 1)


#: The locals of SB3's ``collect_rollouts`` that finishing a step early reads.
_STEP_LOCALS = ("replay_buffer", "buffer_actions", "new_obs", "rewards", "dones", "infos", "num_collected_steps")


class _FinishStep(BaseCallback):
    """Runs before every other callback: finishes the model's bookkeeping for the step."""

    def _on_step(self) -> bool:
        cast("ResumableOffPolicy", self.model)._finish_step(self.locals)  # the model this callback was chained into
        return True


class ResumableOffPolicy:
    """Mixin for an SB3 ``OffPolicyAlgorithm`` (put it first among the bases): lossless save and resume at any step.

    Also :meth:`schedule_state`, the values of every schedule a resume must continue; a subclass
    that adds a schedule (say a robust-training epsilon) adds its value there, and the resume test
    then checks it too. Such a schedule must be a function of state that ``save`` keeps (as the
    exploration rate is of ``_current_progress_remaining``), not of anything in ``_excluded_save_params``.
    """

    # Class-level defaults: files saved without them (older versions) load with nothing pending.
    _step_finished = False  # SB3's own post-callback calls for this step are to be skipped
    _pending_episodes = 0  # episodes that ended at the last step, not yet counted by SB3
    _train_pending = False  # the last step completed a rollout whose training has not run
    _rollout_steps = 0  # steps (and episodes) collected in the current, incomplete rollout
    _rollout_episodes = 0
    _carried_steps = 0  # the part of the current collect_rollouts call carried over from an interrupted one
    _carried_episodes = 0
    _pending_rollout_env_steps = 0  # the env steps of the rollout whose training is pending (for gradient_steps=-1)
    _log_interval: int | None = None

    # The methods below override SB3's OffPolicyAlgorithm / BaseAlgorithm methods of the same name.
    def learn(self, total_timesteps: int, callback: MaybeCallback = None, log_interval: int = 4, **kwargs: Any) -> Any:
        check_learn_budget(self, total_timesteps, kwargs.get("reset_num_timesteps", True))  # type: ignore[arg-type]
        self._log_interval = log_interval  # for the episodes a resumed step still has to count
        return super().learn(total_timesteps, callback=callback, log_interval=log_interval, **kwargs)  # type: ignore[misc]

    def _setup_learn(self, total_timesteps: int, callback: MaybeCallback = None, reset_num_timesteps: bool = True,
                     tb_log_name: str = "run", progress_bar: bool = False) -> tuple[int, BaseCallback]:  # fmt: skip
        # A VecEnv may say that its rows are no training stream (rows that wait without a done, say):
        # its transitions would be stored as if they were flown.
        reason = getattr(self.env, "not_a_training_stream", None)  # type: ignore[attr-defined]
        if isinstance(reason, str):
            raise ValueError(f"{type(self).__name__} cannot learn on this env: {reason}")
        total, callback = super()._setup_learn(  # type: ignore[misc]
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        if reset_num_timesteps:
            self._clear_pending()
        else:
            self._complete_interrupted_step()
        return total, callback

    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        if isinstance(callback, list):
            callback = CallbackList(callback)
        elif callback is not None and not isinstance(callback, BaseCallback):
            callback = ConvertCallback(callback)
        chain: list[BaseCallback] = [_FinishStep()] if callback is None else [_FinishStep(), callback]
        if progress_bar and not sys.stdout.isatty():
            # A rich progress bar writes nothing to a log file or a pipe until the end: print plain lines there.
            chain.append(ProgressLines())
            progress_bar = False
        return super()._init_callback(chain, progress_bar)  # type: ignore[misc]

    def collect_rollouts(
        self,
        env: VecEnv,
        callback: BaseCallback,
        train_freq: TrainFreq,
        replay_buffer: ReplayBuffer,
        action_noise: ActionNoise | None = None,
        learning_starts: int = 0,
        log_interval: int | None = None,
    ) -> RolloutReturn:
        self._step_finished = False
        self._carried_steps, self._carried_episodes = self._rollout_steps, self._rollout_episodes
        carried = self._carried_steps if train_freq.unit == TrainFrequencyUnit.STEP else self._carried_episodes
        if carried:  # an interrupted rollout: collect only what it still lacked
            train_freq = TrainFreq(max(train_freq.frequency - carried, 1), train_freq.unit)
        rollout = super().collect_rollouts(  # type: ignore[misc]
            env, callback, train_freq, replay_buffer, action_noise, learning_starts, log_interval
        )
        if rollout.continue_training:  # the rollout ended normally: SB3 counted its episodes, and learn trains next
            self._clear_pending()
            if self._carried_steps or self._carried_episodes:
                rollout = RolloutReturn(
                    rollout.episode_timesteps + self._carried_steps * env.num_envs,
                    rollout.n_episodes + self._carried_episodes,
                    True,
                )
        self._carried_steps = self._carried_episodes = 0
        return rollout

    def _update_info_buffer(self, infos: list[dict[str, Any]], dones: np.ndarray | None = None) -> None:
        if not self._step_finished:
            super()._update_info_buffer(infos, dones)  # type: ignore[misc]

    def _store_transition(self, replay_buffer: ReplayBuffer, buffer_action: np.ndarray, new_obs: Any,
                          reward: np.ndarray, dones: np.ndarray, infos: list[dict[str, Any]]) -> None:  # fmt: skip
        if not self._step_finished:
            super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)  # type: ignore[misc]

    def _on_step(self) -> None:
        if self._step_finished:
            self._step_finished = False  # the last of SB3's post-callback calls this step
            return
        super()._on_step()  # type: ignore[misc]

    # ------------------------------------------------------------------ the bookkeeping itself
    def _finish_step(self, step_locals: dict[str, Any]) -> None:
        """Do now what ``collect_rollouts`` does after the callbacks, so that a checkpoint holds a finished step."""
        if not all(name in step_locals for name in _STEP_LOCALS):
            return  # not SB3's collect_rollouts as we know it: leave SB3's order alone
        self._step_finished = False
        new_obs, rewards, dones, infos = (step_locals[name] for name in ("new_obs", "rewards", "dones", "infos"))
        self._update_info_buffer(infos, dones)
        self._store_transition(step_locals["replay_buffer"], step_locals["buffer_actions"], new_obs, rewards, dones, infos)
        self._update_current_progress_remaining(self.num_timesteps, self._total_timesteps)  # type: ignore[attr-defined]
        self._on_step()
        self._step_finished = True
        # Still to come (after the callbacks) are SB3's episode count and, at a rollout's end, the training.
        self._pending_episodes = int(np.count_nonzero(dones))
        steps = self._carried_steps + step_locals["num_collected_steps"]
        episodes = self._carried_episodes + step_locals.get("num_collected_episodes", 0) + self._pending_episodes
        complete = not should_collect_more_steps(self.train_freq, steps, episodes)  # type: ignore[attr-defined]
        self._train_pending = complete
        self._rollout_steps, self._rollout_episodes = (steps, episodes) if not complete else (0, 0)
        self._pending_rollout_env_steps = steps * self.n_envs  # type: ignore[attr-defined]

    def _complete_interrupted_step(self) -> None:
        """Count the episodes and run the training that an interrupted step left (for ``reset_num_timesteps=False``)."""
        self._step_finished = False
        for _ in range(self._pending_episodes):
            self._episode_num += 1  # type: ignore[attr-defined]
            if self._log_interval is not None and self._episode_num % self._log_interval == 0:  # type: ignore[attr-defined]
                self.dump_logs()  # type: ignore[attr-defined]
        self._pending_episodes = 0
        if self._train_pending:
            self._train_pending = False
            if self.num_timesteps > 0 and self.num_timesteps > self.learning_starts:  # type: ignore[attr-defined]
                gradient_steps = self.gradient_steps if self.gradient_steps >= 0 else self._pending_rollout_env_steps  # type: ignore[attr-defined]
                if gradient_steps > 0:
                    self.train(batch_size=self.batch_size, gradient_steps=gradient_steps)  # type: ignore[attr-defined]

    def _clear_pending(self) -> None:
        self._pending_episodes = 0
        self._train_pending = False
        self._rollout_steps = self._rollout_episodes = 0

    def schedule_state(self) -> dict[str, float]:
        """The value of every schedule and counter that a lossless resume continues.

        ``num_timesteps``, ``n_updates``, ``progress_remaining``, the optimizer's
        ``learning_rate``, and for DQN-like models ``exploration_rate`` and ``target_update_calls``
        (the target network updates when it is a multiple of ``target_update_interval // n_envs``).
        """
        state: dict[str, float] = {
            "num_timesteps": self.num_timesteps,  # type: ignore[attr-defined]
            "n_updates": self._n_updates,  # type: ignore[attr-defined]
            "progress_remaining": self._current_progress_remaining,  # type: ignore[attr-defined]
            "learning_rate": self.policy.optimizer.param_groups[0]["lr"],  # type: ignore[attr-defined]
        }
        if hasattr(self, "exploration_rate"):
            state["exploration_rate"] = self.exploration_rate
        if hasattr(self, "_n_calls"):
            state["target_update_calls"] = self._n_calls
        return state
