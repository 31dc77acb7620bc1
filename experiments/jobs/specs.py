"""Job specs: what one training or evaluation job does, as plain data.

A spec is a frozen dataclass of JSON data, so it pickles to a worker process (or a Ray task),
round-trips through JSON (``spec_to_dict`` / ``spec_from_dict``) and is stored with the record it
produces. A job is a pure function of its spec and a results folder (:func:`experiments.jobs.runner.execute`).
"""

from __future__ import annotations

import hashlib
import importlib
import json
import math
import re
from dataclasses import asdict, dataclass, field, fields
from typing import Any, ClassVar

import freeflight

from experiments.jobs.defences import validate_robust
from experiments.jobs.records import is_checkpoint, record_algorithm
from experiments.jobs.schedules import validate_learning_rate
from experiments.jobs.settings import as_json_data, evaluation_env_kwargs, load_settings
from sb3_safedqn.attacks.wrapper import TARGET_LABELS
from sb3_safedqn.robust import WorstCaseSafety

#: Algorithms by name; any other class is named ``"package.module:Class"``.
ALGORITHMS = {"DQN": "stable_baselines3:DQN", "SafeDQN": "sb3_safedqn:SafeDQN", "RobustDQN": "sb3_safedqn:RobustDQN"}
#: VecEnv classes by name, called as ``cls(n_envs, **env_kwargs)``; any other is ``"package.module:Class"``.
#: The multi-agent runs' specs name their VecEnv by the path it had when they were trained (their digests).
VEC_ENVS = {
    "FreeFlightVecEnv": "freeflight:FreeFlightVecEnv",
    "experiments.multi_agent:aircraft_rows": "experiments.jobs.vec_envs:aircraft_rows",
}
#: SB3 features extractors by name, for ``policy_kwargs["features_extractor_class"]`` (a class cannot be JSON data).
FEATURES_EXTRACTORS = {
    "ResidualMlpExtractor": "sb3_safedqn.common.torch_layers:ResidualMlpExtractor",
    "NeighbourAttentionExtractor": "sb3_safedqn.common.neighbour_attention:NeighbourAttentionExtractor",
}
#: Policies beyond the algorithms' own aliases (``"MlpPolicy"``, ...), for ``TrainSpec.policy``.
POLICIES = {"DuelingMlpPolicy": "sb3_safedqn.common.dueling:DuelingDQNPolicy"}
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
TIMINGS = ("always", "uniform", "st")
TARGETS = ("goal", "safety", "total")
PERTURBATIONS = ("fgsm", "pgd", "violation-pgd")
#: The perturbations that take PGD's steps and restarts.
ITERATED = ("pgd", "violation-pgd")


def _resolve(name: str, aliases: dict[str, str], what: str) -> type:
    path = aliases.get(name, name) if isinstance(name, str) else ""
    module_name, _, class_name = path.partition(":")
    if not class_name:
        raise ValueError(f"{what} must be one of {sorted(aliases)} or 'package.module:Class', got {name!r}")
    return getattr(importlib.import_module(module_name), class_name)


def resolve_algorithm(name: str) -> type:
    """The SB3 algorithm class for ``"DQN"``, ``"SafeDQN"`` or ``"package.module:Class"``."""
    return _resolve(name, ALGORITHMS, "algorithm")


def resolve_vec_env(name: str) -> type:
    """The VecEnv class for ``"FreeFlightVecEnv"`` or ``"package.module:Class"``."""
    return _resolve(name, VEC_ENVS, "vec_env")


def resolve_policy(name: str) -> str | type:
    """The policy for ``TrainSpec.policy``: a class for a name of :data:`POLICIES` or ``"package.module:Class"``,
    else the name itself (one of the algorithm's ``policy_aliases``, which the algorithm checks)."""
    if name in POLICIES or ":" in name:
        return _resolve(name, POLICIES, "policy")
    return name


def resolve_policy_kwargs(policy_kwargs: dict[str, Any]) -> dict[str, Any]:
    """``policy_kwargs`` with a named ``features_extractor_class`` replaced by the class."""
    name = policy_kwargs.get("features_extractor_class")
    if name is None:
        return policy_kwargs
    return {**policy_kwargs, "features_extractor_class": _resolve(name, FEATURES_EXTRACTORS, "features_extractor_class")}


def _check_class_name(what: str, value: Any, aliases: dict[str, str]) -> None:
    """The form of a class name, checked when a spec is made (the import happens in the job)."""
    if not (isinstance(value, str) and (value in aliases or re.match(r"^[\w.]+:\w+$", value))):
        raise ValueError(f"{what} must be one of {sorted(aliases)} or 'package.module:Class', got {value!r}")


def _check_int(name: str, value: Any, minimum: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")


def _check_name(name: str, value: Any) -> None:
    if not isinstance(value, str) or not _NAME.match(value):
        raise ValueError(f"{name} must be a file-name-safe string (letters, digits, '.', '_', '-'), got {value!r}")


def _normalise(spec: Any, *names: str) -> None:
    """Store dict fields as JSON reads them back (tuples as lists), so that a spec equals its round trip."""
    for name in names:
        object.__setattr__(spec, name, as_json_data(getattr(spec, name), f"{type(spec).__name__}.{name}"))


#: Transitions a warm-started run collects with the natural model's policy before fine-tuning trains
#: (its replay buffer is not in the checkpoint), at most a WARM_START_SHARE of its budget.
WARM_START_LEARNING_STARTS = 5000
WARM_START_SHARE = 1 / 40


def warm_start_learning_starts(timesteps: int) -> int:
    """A warm-started run's default ``learning_starts`` for a budget of ``timesteps``."""
    return min(WARM_START_LEARNING_STARTS, int(timesteps * WARM_START_SHARE))


_WARM_START_OPTIONS = ("exploration_initial_eps", "exploration_final_eps", "exploration_fraction", "learning_starts")
#: What a warm-started run's hyperparameters may set: the rest is the checkpoint's.
_WARM_START_HYPERPARAMETERS = ("robust", "learning_rate")


def _check_warm_start(spec: TrainSpec) -> None:
    warm = spec.warm_start
    if not isinstance(warm, dict) or not isinstance(warm.get("run"), str):
        raise ValueError(f"TrainSpec {spec.name}: warm_start must be None or a dict with the 'run' to fine-tune, got {warm!r}")
    _check_name("TrainSpec.warm_start['run']", warm["run"])
    if warm["run"] == spec.name:
        raise ValueError(f"TrainSpec {spec.name}: warm_start['run'] names the run itself; name the natural run to fine-tune")
    unknown = sorted(set(warm) - {"run", "checkpoint", *_WARM_START_OPTIONS})
    if unknown:
        raise ValueError(
            f"TrainSpec {spec.name}: warm_start has no keys {unknown}; its keys: {['run', 'checkpoint', *_WARM_START_OPTIONS]}"
        )
    if warm.get("checkpoint", "selected") not in ("selected", "last"):
        raise ValueError(
            f"TrainSpec {spec.name}: warm_start['checkpoint'] must be 'selected' or 'last', got {warm['checkpoint']!r}"
        )
    for name in ("exploration_initial_eps", "exploration_final_eps", "exploration_fraction"):
        value = warm.get(name, 0.5)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
            raise ValueError(f"TrainSpec {spec.name}: warm_start[{name!r}] must be a number in [0, 1], got {value!r}")
    _check_int(f"TrainSpec {spec.name}: warm_start['learning_starts']", warm.get("learning_starts", 0), 0)
    extra = sorted(set(spec.hyperparameters) - set(_WARM_START_HYPERPARAMETERS))
    if extra:
        raise ValueError(
            f"TrainSpec {spec.name}: a warm-started run takes its hyperparameters from its checkpoint; it may set only "
            f"{list(_WARM_START_HYPERPARAMETERS)}, got {extra}"
        )


def _check_curriculum(spec: TrainSpec) -> None:
    stages: Any = spec.curriculum
    shaped = isinstance(stages, (list, tuple)) and len(stages) > 0
    shaped = shaped and all(isinstance(s, (list, tuple)) and len(s) == 2 and isinstance(s[1], dict) for s in stages)
    starts = [s[0] for s in stages] if shaped else []
    if not shaped or any(not isinstance(t, int) or isinstance(t, bool) for t in starts):
        raise ValueError(
            f"TrainSpec {spec.name}: curriculum must be None or a non-empty list of [first transition, env settings] "
            f"pairs, got {stages!r}"
        )
    if starts[0] != 0 or starts != sorted(set(starts)) or starts[-1] >= spec.timesteps or any(t % spec.n_envs for t in starts):
        raise ValueError(
            f"TrainSpec {spec.name}: the curriculum's first transitions must start at 0 and increase, all below "
            f"timesteps ({spec.timesteps}) and on a step of the {spec.n_envs} envs (multiples of n_envs), got {starts}"
        )
    if spec.warm_start is not None:
        raise ValueError(f"TrainSpec {spec.name}: a warm-started run has no curriculum (it fine-tunes in env_kwargs)")
    object.__setattr__(spec, "curriculum", [[start, dict(settings)] for start, settings in stages])


def _check_milestones(spec: TrainSpec) -> None:
    milestones = spec.milestones
    valid = isinstance(milestones, (list, tuple)) and all(
        isinstance(t, int) and not isinstance(t, bool) and 0 < t <= spec.timesteps and t % spec.eval_every == 0
        for t in milestones
    )
    if not valid or list(milestones) != sorted(set(milestones)):
        raise ValueError(
            f"TrainSpec {spec.name}: milestones must be distinct increasing multiples of eval_every ({spec.eval_every}) "
            f"in (0, timesteps={spec.timesteps}], got {milestones!r}"
        )
    object.__setattr__(spec, "milestones", list(milestones))


@dataclass(frozen=True)
class ScenarioSet:
    """Paired scenarios: ``freeflight.paired_scenarios(n, n_routes, base_seed)``, the same cases for every model.

    :param n: number of scenarios.
    :param n_routes: route count of every scenario; None lets the env draw it from its own range
        (the seed still fixes the scenario).
    :param base_seed: seed of the first one.
    """

    n: int
    n_routes: int | None
    base_seed: int

    def __post_init__(self) -> None:
        _check_int("ScenarioSet.n", self.n, 1)
        if self.n_routes is not None:
            _check_int("ScenarioSet.n_routes", self.n_routes, 1)
        _check_int("ScenarioSet.base_seed", self.base_seed, 0)

    def pairs(self) -> list[tuple[int, dict[str, Any] | None]]:
        if self.n_routes is None:
            return [(self.base_seed + i, None) for i in range(self.n)]
        return list(freeflight.paired_scenarios(self.n, self.n_routes, self.base_seed))


@dataclass(frozen=True)
class TrainSpec:
    """Train one model on FreeFlight, checkpointing and evaluating on the validation scenarios every ``eval_every``.

    :param name: the run's name (file names in the results folder).
    :param algorithm: ``"DQN"``, ``"SafeDQN"`` or ``"package.module:Class"``.
    :param timesteps: training transitions, all envs together.
    :param seed: the model's seed.
    :param env_kwargs: the training env's settings.
    :param hyperparameters: the algorithm's constructor arguments (``learning_rate`` may be a
        schedule, see :mod:`experiments.schedules`; ``robust`` a defence, see :mod:`experiments.defences`).
    :param validation: the scenarios of the training curve and of checkpoint selection.
    :param eval_every: transitions between evaluations (and checkpoints); a multiple of ``n_envs``
        that divides ``timesteps``.
    :param n_envs: training envs stepped together.
    :param policy: the policy: one of the algorithm's aliases (``"MlpPolicy"``), of :data:`POLICIES`
        (``"DuelingMlpPolicy"``), or ``"package.module:Class"``.
    :param validation_n_envs: envs of the validation evaluation.
    :param vec_env: the VecEnv class of training and validation, ``cls(n_envs, **env_kwargs)``.
    :param tags: labels copied into the run record (``model``, ``k``, ...); they do not change training.
    :param curriculum: a curriculum over training envs (:class:`sb3_safedqn.common.curriculum.EnvCurriculum`):
        ``[[first transition, env settings over env_kwargs], ...]``, the first at 0, in increasing order;
        the training env of a stage is ``vec_env(n_envs, **{**env_kwargs, **settings})`` (as many rows in
        every stage; for multi-agent FreeFlight, ``{"n_aircraft": 5}`` and so on). Validation plays
        ``env_kwargs``, the target. None: ``env_kwargs`` throughout.
    :param milestones: transitions (each a multiple of ``eval_every``) at which the model is also kept
        as the checkpoint ``t<transitions>`` (:func:`experiments.jobs.records.milestone_checkpoint`), to evaluate a budget's
        intermediate points; ``[]``: none.
    :param warm_start: fine-tune another run's checkpoint instead of training from scratch (the field's warm
        start, ``setup_fine_tuning`` of :class:`sb3_safedqn.SafeDQN` and :class:`sb3_safedqn.RobustDQN`):
        ``{"run": <run name>, "checkpoint": "selected" | "last"}`` and optionally ``fine_tune``'s
        ``exploration_initial_eps``, ``exploration_final_eps``, ``exploration_fraction`` and
        ``learning_starts`` (default :func:`warm_start_learning_starts`: 5000, at most a 40th of the budget).
        The network, replay-buffer
        settings and every hyperparameter come from the checkpoint; ``hyperparameters`` then holds only
        what fine-tuning sets: ``robust`` and, optionally, ``learning_rate``. ``timesteps`` is the
        fine-tuning budget, counted from 0.
    """

    kind: ClassVar[str] = "train"
    name: str
    algorithm: str
    timesteps: int
    seed: int
    env_kwargs: dict[str, Any]
    hyperparameters: dict[str, Any]
    validation: ScenarioSet
    eval_every: int
    n_envs: int = 16
    policy: str = "MlpPolicy"
    validation_n_envs: int = 50
    vec_env: str = "FreeFlightVecEnv"
    tags: dict[str, Any] = field(default_factory=dict)
    warm_start: dict[str, Any] | None = None
    curriculum: list[Any] | None = None
    milestones: list[int] = field(default_factory=list)

    def __post_init__(self) -> None:
        _check_name("TrainSpec.name", self.name)
        _check_class_name("TrainSpec.algorithm", self.algorithm, ALGORITHMS)
        _check_class_name("TrainSpec.vec_env", self.vec_env, VEC_ENVS)
        if not (isinstance(self.policy, str) and re.match(r"^[\w.]+(:\w+)?$", self.policy)):
            raise ValueError(
                f"TrainSpec.policy must be an algorithm's policy alias, one of {sorted(POLICIES)} or 'package.module:Class', "
                f"got {self.policy!r}"
            )
        for name, minimum in (("timesteps", 1), ("seed", 0), ("eval_every", 1), ("n_envs", 1), ("validation_n_envs", 1)):
            _check_int(f"TrainSpec.{name}", getattr(self, name), minimum)
        if self.eval_every % self.n_envs or self.timesteps % self.eval_every:
            raise ValueError(
                f"TrainSpec {self.name}: eval_every ({self.eval_every}) must be a multiple of n_envs ({self.n_envs}) "
                f"and divide timesteps ({self.timesteps}), so that every evaluation and checkpoint falls on a step "
                "and the last one on the end of training"
            )
        if not isinstance(self.validation, ScenarioSet):
            raise TypeError(f"TrainSpec.validation must be a ScenarioSet, got {self.validation!r}")
        if "seed" in self.hyperparameters:
            raise ValueError("TrainSpec: pass the seed as TrainSpec.seed, not in hyperparameters")
        if "learning_rate" in self.hyperparameters:
            validate_learning_rate(self.hyperparameters["learning_rate"])
        if "robust" in self.hyperparameters:
            validate_robust(self.hyperparameters["robust"])
        extractor = (self.hyperparameters.get("policy_kwargs") or {}).get("features_extractor_class")
        if extractor is not None:
            _check_class_name("TrainSpec policy_kwargs['features_extractor_class']", extractor, FEATURES_EXTRACTORS)
        if self.warm_start is not None:
            _check_warm_start(self)
        if self.curriculum is not None:
            _check_curriculum(self)
        _check_milestones(self)
        optional = [name for name in ("warm_start", "curriculum") if getattr(self, name) is not None]
        _normalise(self, "env_kwargs", "hyperparameters", "tags", *optional)

    @property
    def validation_env_kwargs(self) -> dict[str, Any]:
        """The validation env: the evaluation settings of ``env_kwargs`` with the validation route count."""
        env = evaluation_env_kwargs(self.env_kwargs)
        return env if self.validation.n_routes is None else {**env, "n_routes": self.validation.n_routes}


@dataclass(frozen=True)
class AttackSpec:
    """An observation attack around the evaluation env (:class:`sb3_safedqn.attacks.VecAttack`).

    :param epsilon: the l-infinity budget.
    :param timing: ``"always"``, ``"uniform"`` (``value`` is the frequency) or ``"st"`` (strategically
        timed, ``value`` is beta).
    :param target: the scores the attack aims at: ``"goal"``, ``"safety"`` or ``"total"``.
    :param value: the timing's parameter.
    :param perturbation: ``"fgsm"``, ``"pgd"`` or ``"violation-pgd"`` (the adaptive attack,
        :class:`sb3_safedqn.robust.ViolationPGD`: PGD on the decision's violation R instead of the
        ``target`` head's cross-entropy; ``target`` then only sets the timing's preferences).
    :param seed: the attack's seed (uniform timing).
    :param steps: PGD's steps (None: the library's default, 10); FGSM takes none.
    :param restarts: PGD's random restarts (None: one start); FGSM takes none.
    :param label: the action the untargeted loss pushes away from, :class:`~sb3_safedqn.attacks.VecAttack`'s
        ``label`` (None: its default, the model's clean action; ``"safety"``: the paper's goal-attack label).
    :param aircraft: attack only this aircraft of every airspace of a multi-agent VecEnv (its rows
        ``airspace * n_aircraft + aircraft``); None: every row.
    """

    epsilon: float
    timing: str
    target: str
    value: float | None = None
    perturbation: str = "fgsm"
    seed: int = 0
    steps: int | None = None
    restarts: int | None = None
    label: str | None = None
    aircraft: int | None = None

    def __post_init__(self) -> None:
        if self.timing not in TIMINGS:
            raise ValueError(f"AttackSpec.timing must be one of {TIMINGS}, got {self.timing!r}")
        if self.target not in TARGETS:
            raise ValueError(f"AttackSpec.target must be one of {TARGETS}, got {self.target!r}")
        if self.perturbation not in PERTURBATIONS:
            raise ValueError(f"AttackSpec.perturbation must be one of {PERTURBATIONS}, got {self.perturbation!r}")
        if self.steps is not None:
            if self.perturbation not in ITERATED:
                raise ValueError(f"AttackSpec.steps is PGD's; {self.perturbation!r} takes none, got steps={self.steps!r}")
            _check_int("AttackSpec.steps", self.steps, 1)
        if self.restarts is not None:
            if self.perturbation not in ITERATED:
                raise ValueError(
                    f"AttackSpec.restarts is PGD's; {self.perturbation!r} takes none, got restarts={self.restarts!r}"
                )
            _check_int("AttackSpec.restarts", self.restarts, 1)
        if self.label is not None and self.label not in TARGET_LABELS:
            raise ValueError(f"AttackSpec.label must be None or one of {TARGET_LABELS}, got {self.label!r}")
        if self.aircraft is not None:
            _check_int("AttackSpec.aircraft", self.aircraft, 0)
        if (self.value is None) != (self.timing == "always"):
            raise ValueError(
                f"AttackSpec: timing {self.timing!r} {'takes no' if self.timing == 'always' else 'needs a'} value"
            )


@dataclass(frozen=True)
class EvalSpec:
    """Evaluate one checkpoint of a finished run (or a pilot that needs no training) on paired
    scenarios, clean or under attack.

    :param run: the run's name (with ``pilot``: a name for the pilot).
    :param algorithm: its algorithm (to load the checkpoint); with ``pilot``, the pilot's class.
    :param env_kwargs: the evaluation env's settings.
    :param scenarios: the paired scenarios.
    :param checkpoint: ``"selected"`` (best validation score) or ``"last"``.
    :param n_envs: envs of the evaluation.
    :param attack: an attack, or None for a clean evaluation.
    :param keep_episodes: keep the per-episode records (Table 1 pools them over seeds).
    :param probe_steps: also record the attack's clean preference values over this many steps of
        seeded episodes (the strategically-timed attacks set beta from them).
    :param vec_env: the VecEnv class, ``cls(n_envs, **env_kwargs)``.
    :param tags: labels copied into the record (``model``, ``routes``, ``figure``, ...).
    :param certify_epsilon: also certify every evaluated decision at this l-inf radius and record the
        certified rate (``evaluate_safety``'s ``certify_epsilon``); None: not measured.
    :param pilot: evaluate ``algorithm(**pilot)`` (a hand-written pilot, such as
        :class:`freeflight.pilots.HeuristicPilot`) instead of a run's checkpoint; None: the checkpoint.
    :param keep_scenarios: also keep the multi-agent VecEnv's summary of every airspace scenario it
        played (``completed_scenarios``).
    :param probe_seed: the seed of the probe's episodes (``VecEnv.seed``); None: the scenarios' base seed.
    :param robust_selection: act by SafeDQN's worst-case safety rule,
        :class:`sb3_safedqn.robust.WorstCaseSafety`'s arguments (``{"epsilon": 0.01, "method": "crown"}``);
        None: the checkpoint's own rule. Only SafeDQN checkpoints have it.
    :param certificate: how ``certify_epsilon`` certifies: ``evaluate_safety``'s ``certify_method``,
        ``certify_part`` and ``certify_every`` without the prefix (``{"method": "crown", "part": "safety",
        "every": 25}``); None: IBP, the whole decision, every step.
    :param timed: also record the CPU and wall seconds of playing the scenarios (``seconds``): the speed of
        an evaluation, which differs from run to run, so it is kept only where a study reports it.
    """

    kind: ClassVar[str] = "evaluate"
    run: str
    algorithm: str
    env_kwargs: dict[str, Any]
    scenarios: ScenarioSet
    checkpoint: str = "selected"
    n_envs: int = 100
    attack: AttackSpec | None = None
    keep_episodes: bool = False
    probe_steps: int = 0
    vec_env: str = "FreeFlightVecEnv"
    tags: dict[str, Any] = field(default_factory=dict)
    certify_epsilon: float | None = None
    pilot: dict[str, Any] | None = None
    keep_scenarios: bool = False
    probe_seed: int | None = None
    robust_selection: dict[str, Any] | None = None
    certificate: dict[str, Any] | None = None
    timed: bool = False

    def __post_init__(self) -> None:
        _check_name("EvalSpec.run", self.run)
        _check_class_name("EvalSpec.algorithm", self.algorithm, ALGORITHMS)
        _check_class_name("EvalSpec.vec_env", self.vec_env, VEC_ENVS)
        if not is_checkpoint(self.checkpoint):
            raise ValueError(
                "EvalSpec.checkpoint must be 'selected', 'last' or a run's milestone 't<transitions>', "
                f"got {self.checkpoint!r}"
            )
        _check_int("EvalSpec.n_envs", self.n_envs, 1)
        _check_int("EvalSpec.probe_steps", self.probe_steps, 0)
        if self.probe_steps and self.attack is None:
            raise ValueError("EvalSpec: probe_steps needs an attack (its preference values are what is probed)")
        if self.certify_epsilon is not None and not (
            isinstance(self.certify_epsilon, (int, float))
            and not isinstance(self.certify_epsilon, bool)
            and math.isfinite(self.certify_epsilon)
            and self.certify_epsilon >= 0
        ):
            raise ValueError(f"EvalSpec.certify_epsilon must be None or a finite number >= 0, got {self.certify_epsilon!r}")
        if self.pilot is not None and not isinstance(self.pilot, dict):
            raise TypeError(f"EvalSpec.pilot must be None or the pilot's keyword arguments (a dict), got {self.pilot!r}")
        for name in ("keep_scenarios", "timed"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"EvalSpec.{name} must be a bool, got {getattr(self, name)!r}")
        if self.probe_seed is not None:
            _check_int("EvalSpec.probe_seed", self.probe_seed, 0)
        if self.robust_selection is not None:
            if not isinstance(self.robust_selection, dict) or set(self.robust_selection) - {"epsilon", "method"}:
                raise ValueError(
                    "EvalSpec.robust_selection must be None or WorstCaseSafety's arguments, a dict with 'epsilon' and "
                    f"optionally 'method', got {self.robust_selection!r}"
                )
            WorstCaseSafety(**self.robust_selection)  # its own checks name the bad value
        if self.certificate is not None:
            _check_certificate(self.certificate, self.certify_epsilon)
        if self.robust_selection is not None and self.pilot is not None:
            raise ValueError("EvalSpec: robust_selection is SafeDQN's rule; a pilot has none")
        _normalise(self, "env_kwargs", "tags", *(name for name in ("pilot", "certificate") if getattr(self, name) is not None))


#: The keys of EvalSpec.certificate, and what each may be.
CERTIFICATE_KEYS = {"method": ("ibp", "crown-ibp", "crown"), "part": ("decision", "safety"), "every": None}


def _check_certificate(certificate: Any, certify_epsilon: float | None) -> None:
    if not isinstance(certificate, dict):
        raise ValueError(
            f"EvalSpec.certificate must be None or a dict with keys {sorted(CERTIFICATE_KEYS)}, got {certificate!r}"
        )
    if certify_epsilon is None:
        raise ValueError("EvalSpec.certificate says how certify_epsilon certifies: set certify_epsilon too")
    unknown = sorted(set(certificate) - set(CERTIFICATE_KEYS))
    if unknown:
        raise ValueError(f"EvalSpec.certificate has no keys {unknown}; its keys: {sorted(CERTIFICATE_KEYS)}")
    for key, allowed in CERTIFICATE_KEYS.items():
        if key in certificate and allowed is not None and certificate[key] not in allowed:
            raise ValueError(f"EvalSpec.certificate[{key!r}] must be one of {allowed}, got {certificate[key]!r}")
    _check_int("EvalSpec.certificate['every']", certificate.get("every", 1), 1)


Spec = TrainSpec | EvalSpec
_KINDS: dict[str, type] = {TrainSpec.kind: TrainSpec, EvalSpec.kind: EvalSpec}


#: Fields added after the first results were written, with their defaults: a spec's dict leaves them out
#: while they have their default, so that it reads (and digests) as before they existed.
_RECORD_DEFAULTS = {
    "pilot": None,
    "keep_scenarios": False,
    "probe_seed": None,
    "robust_selection": None,
    "certificate": None,
    "timed": False,
}
_TRAIN_RECORD_DEFAULTS: dict[str, Any] = {"warm_start": None, "curriculum": None, "milestones": []}
_ATTACK_RECORD_DEFAULTS = {"aircraft": None}


def _without_defaults(data: dict[str, Any], defaults: dict[str, Any]) -> dict[str, Any]:
    return {
        key: value
        for key, value in data.items()
        if not (key in defaults and value == defaults[key] and type(value) is type(defaults[key]))
    }


def attack_to_dict(attack: AttackSpec) -> dict[str, Any]:
    """The attack as JSON data."""
    return _without_defaults(asdict(attack), _ATTACK_RECORD_DEFAULTS)


def spec_to_dict(spec: Spec) -> dict[str, Any]:
    """The spec as JSON data, with its ``kind``."""
    data = {"kind": spec.kind, **asdict(spec)}
    if isinstance(spec, TrainSpec):
        data = _without_defaults(data, _TRAIN_RECORD_DEFAULTS)
    if isinstance(spec, EvalSpec):
        data = _without_defaults(data, _RECORD_DEFAULTS)
        if spec.attack is not None:
            data["attack"] = attack_to_dict(spec.attack)
    return data


def spec_from_dict(data: dict[str, Any]) -> Spec:
    """The spec that :func:`spec_to_dict` wrote."""
    data = dict(data)
    kind = data.pop("kind", None)
    if kind not in _KINDS:
        raise ValueError(f"spec kind must be one of {sorted(_KINDS)}, got {kind!r}")
    cls = _KINDS[kind]
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"{cls.__name__} has no fields {unknown}")
    if isinstance(data.get("validation"), dict):
        data["validation"] = ScenarioSet(**data["validation"])
    if isinstance(data.get("scenarios"), dict):
        data["scenarios"] = ScenarioSet(**data["scenarios"])
    if isinstance(data.get("attack"), dict):
        data["attack"] = AttackSpec(**data["attack"])
    return cls(**data)


#: Fields added after the first caches were written but before the records left them out (see
#: :func:`spec_to_dict`): the digest leaves them out while they have these defaults, as it did before they existed.
_DIGEST_DEFAULTS = {"certify_epsilon": None}
_ATTACK_DIGEST_DEFAULTS = {"steps": None, "restarts": None, "label": None}


def spec_key(spec: Spec) -> str:
    """A stable digest of what the job computes (tags excluded), for caches and equality across processes."""
    data = _without_defaults(spec_to_dict(spec), _DIGEST_DEFAULTS)
    data.pop("tags", None)
    if isinstance(data.get("attack"), dict):
        data["attack"] = _without_defaults(data["attack"], _ATTACK_DIGEST_DEFAULTS)
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def training_spec(
    name: str,
    algorithm: str,
    timesteps: int,
    seed: int,
    validation: ScenarioSet,
    eval_every: int,
    env_kwargs: dict[str, Any] | None = None,
    hyperparameters: dict[str, Any] | None = None,
    settings_algorithm: str | None = None,
    tags: dict[str, Any] | None = None,
    **fields: Any,
) -> TrainSpec:
    """A :class:`TrainSpec` from the YAML settings (``hyperparams/<algorithm>.yml``) with overrides.

    :param env_kwargs: env settings over the YAML's ``env_kwargs`` (route count, observation, reward).
    :param hyperparameters: hyperparameters over the YAML's (``policy_kwargs`` merge key by key).
    :param settings_algorithm: the YAML file to read, when it is not ``algorithm.lower()`` (for a
        ``"package.module:Class"`` algorithm).
    :param fields: the other :class:`TrainSpec` fields (``n_envs`` and ``policy`` over the YAML's).
    """
    settings = load_settings(settings_algorithm or algorithm).with_overrides(env_kwargs, hyperparameters)
    fields = {"n_envs": settings.n_envs, "policy": settings.policy, **fields}
    return TrainSpec(
        name=name,
        algorithm=algorithm,
        timesteps=timesteps,
        seed=seed,
        env_kwargs=settings.env_kwargs,
        hyperparameters=settings.model_kwargs(),
        validation=validation,
        eval_every=eval_every,
        tags=tags or {},
        **fields,
    )


def evaluation_of(record: dict[str, Any], n_routes: int | None, scenarios: ScenarioSet, **options: Any) -> EvalSpec:
    """An :class:`EvalSpec` for a finished run, with the settings it was trained with (its record's
    ``env``: what the model saw) and the env's default reward.

    :param record: the run record (``runs/<run>.json``).
    :param n_routes: the evaluation env's route count (None: the training env's).
    :param scenarios: the paired scenarios.
    :param options: the other :class:`EvalSpec` fields.
    """
    env = evaluation_env_kwargs(record["env"])
    if n_routes is not None:
        env = {**env, "n_routes": n_routes}
    if "spec" in record and "vec_env" not in options:
        options["vec_env"] = record["spec"]["vec_env"]
    return EvalSpec(run=record["name"], algorithm=record_algorithm(record), env_kwargs=env, scenarios=scenarios, **options)
