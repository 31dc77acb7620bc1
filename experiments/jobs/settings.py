"""The training settings, read from rl-zoo3 YAML (``hyperparams/<algorithm>.yml``): the one loader.

The YAML is the single source of the hyperparameters and the training env's settings; the
experiments, the demo and rl-zoo3 read the same file, the package data of :mod:`sb3_safedqn.hyperparams`
(the checkout's ``hyperparams/`` links to it). An entry has rl-zoo3's keys: ``n_timesteps``,
``policy``, ``n_envs``, ``env_kwargs``, ``policy_kwargs`` (a string, as rl-zoo3 writes it) and the
algorithm's constructor arguments.

A file may hold several recipes for one env: the env id's own entry (the recipe ``default``, the one
rl-zoo3 trains) and entries keyed ``<env id>@<name>`` (:func:`recipe_key`), which rl-zoo3 never reads.
An entry can take the default's keys with YAML's merge key and override some (``<<: *freeflight``).
"""

from __future__ import annotations

import ast
import copy
import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import yaml

from sb3_safedqn import hyperparams
from sb3_safedqn.hyperparams import Traversable

ENV_ID = "freeflight/FreeFlight-v0"
#: Between an env id and a recipe's name in an entry's key (``freeflight/FreeFlight-v0@fast``). Gymnasium
#: ids cannot contain it, so a recipe's key is never an env id that rl-zoo3 would look up; rl-zoo3 also
#: falls back to a key ``default`` for any env, which is why the default recipe is the env id's entry.
RECIPE_SEPARATOR = "@"
#: The name of the env id's own entry.
DEFAULT_RECIPE = "default"

#: FreeFlightEnv's reward parameters. Training may shape the reward; evaluation always measures with
#: the env's default reward (the paper's), so these are what evaluation drops from the training settings.
REWARD_PARAMETERS = ("goal_reward", "collision_penalty", "conflict_penalty", "step_penalty", "progress_reward")

#: rl-zoo3 keys that configure the run rather than the model; the experiments apply these.
_RUN_KEYS = ("n_timesteps", "policy", "n_envs", "env_kwargs")
#: rl-zoo3 keys that the experiments do not apply. They are refused rather than silently ignored.
_UNSUPPORTED_KEYS = (
    "env_wrapper",
    "vec_env_wrapper",
    "normalize",
    "frame_stack",
    "callback",
    "monitor_kwargs",
    "noise_type",
    "noise_std",
    "replay_buffer_class",
    "replay_buffer_kwargs",
)


def as_json_data(value: Any, name: str) -> Any:
    """``value`` as JSON reads it back (tuples become lists), or a clear error if it is not JSON data."""
    try:
        return json.loads(json.dumps(value, allow_nan=False))
    except (TypeError, ValueError) as error:
        raise TypeError(f"{name} must be JSON data (numbers, strings, bools, lists, dicts), got {value!r}: {error}") from None


def parse_kwargs_string(text: str, name: str = "policy_kwargs") -> dict[str, Any]:
    """A kwargs string as rl-zoo3 writes it (``"dict(net_arch=[128, 64, 32])"`` or a dict literal).

    rl-zoo3 ``eval``s the string; the experiments accept literal values only, so that the settings
    stay JSON data that a run record can hold and a job spec can carry.
    """
    try:
        tree = ast.parse(text.strip(), mode="eval").body
        if isinstance(tree, ast.Call) and isinstance(tree.func, ast.Name) and tree.func.id == "dict" and not tree.args:
            if any(keyword.arg is None for keyword in tree.keywords):
                raise ValueError("** unpacking")
            return {keyword.arg: ast.literal_eval(keyword.value) for keyword in tree.keywords}  # type: ignore[misc]
        value = ast.literal_eval(tree)
    except (SyntaxError, ValueError) as error:
        raise ValueError(
            f"{name} must be 'dict(key=literal, ...)' or a dict literal, got {text!r} ({error}); "
            "non-literal values (classes such as nn.ReLU) are not supported by the experiments"
        ) from None
    if not isinstance(value, dict):
        raise ValueError(f"{name} must describe a dict, got {text!r}")
    return value


@dataclass(frozen=True)
class TrainingSettings:
    """One YAML entry: how to build the training env and the model.

    :param algorithm: the YAML file's name (``"safedqn"``, ``"dqn"``).
    :param env_id: the entry's key.
    :param n_timesteps: rl-zoo3's training budget (the experiments' default budget).
    :param n_envs: envs stepped together (one ``FreeFlightVecEnv`` of this many).
    :param policy: the policy name.
    :param env_kwargs: the training env's settings.
    :param hyperparameters: the algorithm's constructor arguments (``policy_kwargs`` as a dict).
    :param recipe: the entry's recipe name (:data:`DEFAULT_RECIPE` for the env id's own entry).
    """

    algorithm: str
    env_id: str
    n_timesteps: int
    n_envs: int
    policy: str
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    hyperparameters: dict[str, Any] = field(default_factory=dict)
    recipe: str = DEFAULT_RECIPE

    @property
    def eval_env_kwargs(self) -> dict[str, Any]:
        """The evaluation env's settings: the training ones without the reward settings."""
        return evaluation_env_kwargs(self.env_kwargs)

    def model_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for the algorithm's constructor (a fresh copy: safe to change)."""
        return copy.deepcopy(self.hyperparameters)

    def with_overrides(
        self, env_kwargs: dict[str, Any] | None = None, hyperparameters: dict[str, Any] | None = None
    ) -> TrainingSettings:
        """These settings with some env settings or hyperparameters replaced (``policy_kwargs`` merge key by key)."""
        new_hyperparameters = self.model_kwargs()
        for key, value in (hyperparameters or {}).items():
            if key == "policy_kwargs" and isinstance(value, dict):
                new_hyperparameters["policy_kwargs"] = {**new_hyperparameters.get("policy_kwargs", {}), **value}
            else:
                new_hyperparameters[key] = value
        return replace(self, env_kwargs={**self.env_kwargs, **(env_kwargs or {})}, hyperparameters=new_hyperparameters)


def evaluation_env_kwargs(env_kwargs: dict[str, Any]) -> dict[str, Any]:
    """The evaluation env for a model trained with ``env_kwargs``: the same observation, the env's default reward."""
    return {key: value for key, value in env_kwargs.items() if key not in REWARD_PARAMETERS}


def recipe_key(env_id: str, recipe: str) -> str:
    """The YAML key of ``env_id``'s recipe ``recipe``: the env id itself for :data:`DEFAULT_RECIPE`.

    :param env_id: the env's id.
    :param recipe: the recipe's name: a non-empty string without :data:`RECIPE_SEPARATOR`.
    :raises ValueError: for another name.
    """
    if not isinstance(recipe, str) or not recipe or RECIPE_SEPARATOR in recipe:
        raise ValueError(f"a recipe name must be a non-empty string without {RECIPE_SEPARATOR!r}, got {recipe!r}")
    return env_id if recipe == DEFAULT_RECIPE else f"{env_id}{RECIPE_SEPARATOR}{recipe}"


def _entries(algorithm: str, path: str | Path | None) -> tuple[Path | Traversable, dict[str, Any]]:
    """The YAML file of ``algorithm`` (or ``path``) and its entries."""
    file: Path | Traversable = Path(path) if path is not None else hyperparams.file(algorithm)
    if not file.is_file():
        raise ValueError(f"no hyperparameter file {file} for algorithm {algorithm!r}; available: {hyperparams.available()}")
    with file.open() as f:
        return file, yaml.safe_load(f) or {}


def recipes(algorithm: str = "safedqn", env_id: str = ENV_ID, path: str | Path | None = None) -> list[str]:
    """The names of ``env_id``'s recipes in ``<algorithm>.yml`` (or ``path``): :data:`DEFAULT_RECIPE` first
    where the env has its own entry, then the others in the file's order.

    :param algorithm: the file's name, case-insensitive.
    :param env_id: the env's id.
    :param path: another YAML file in the same format.
    """
    _, entries = _entries(algorithm, path)
    prefix = env_id + RECIPE_SEPARATOR
    named = [key[len(prefix) :] for key in entries if isinstance(key, str) and key.startswith(prefix)]
    return [DEFAULT_RECIPE] * (env_id in entries) + named


def load_settings(
    algorithm: str = "safedqn", env_id: str = ENV_ID, path: str | Path | None = None, recipe: str = DEFAULT_RECIPE
) -> TrainingSettings:
    """Read ``<algorithm>.yml`` of :mod:`sb3_safedqn.hyperparams` (or ``path``) and return ``env_id``'s entry
    for ``recipe`` (the key :func:`recipe_key` gives).

    :param algorithm: the file's name, case-insensitive (``"SafeDQN"`` reads ``safedqn.yml``).
    :param env_id: the env's id.
    :param path: another YAML file in the same format.
    :param recipe: the recipe's name; :data:`DEFAULT_RECIPE` is the env id's own entry.
    :raises ValueError: for a missing entry (naming the env's recipes), an rl-zoo3 key the experiments do not
        apply, or a bad value.
    """
    name = recipe_key(env_id, recipe)
    file, entries = _entries(algorithm, path)
    if name not in entries:
        if recipe != DEFAULT_RECIPE:
            raise ValueError(
                f"{file} has no recipe {recipe!r} for env {env_id!r}; its recipes: {recipes(algorithm, env_id, path)}"
            )
        raise ValueError(f"{file} has no entry for env {env_id!r}; entries: {sorted(entries)}")
    entry = dict(entries[name])
    unsupported = sorted(set(entry) & set(_UNSUPPORTED_KEYS))
    if unsupported:
        raise ValueError(f"{file} [{name}]: the experiments do not apply the rl-zoo3 keys {unsupported}")
    for key in ("n_timesteps", "policy"):
        if key not in entry:
            raise ValueError(f"{file} [{name}] needs {key!r}, as every rl-zoo3 entry does")
    n_timesteps = entry["n_timesteps"]
    if not (
        isinstance(n_timesteps, (int, float))
        and math.isfinite(n_timesteps)
        and n_timesteps >= 1
        and n_timesteps == int(n_timesteps)
    ):
        raise ValueError(f"{file} [{name}]: n_timesteps must be a whole number >= 1, got {n_timesteps!r}")
    n_envs = entry.get("n_envs", 1)
    if not isinstance(n_envs, int) or isinstance(n_envs, bool) or n_envs < 1:
        raise ValueError(f"{file} [{name}]: n_envs must be an int >= 1, got {n_envs!r}")
    hyperparameters = {key: value for key, value in entry.items() if key not in _RUN_KEYS}
    if isinstance(hyperparameters.get("policy_kwargs"), str):
        hyperparameters["policy_kwargs"] = parse_kwargs_string(hyperparameters["policy_kwargs"])
    return TrainingSettings(
        algorithm=file.name.rsplit(".", 1)[0],
        env_id=env_id,
        n_timesteps=int(n_timesteps),
        n_envs=n_envs,
        policy=str(entry["policy"]),
        env_kwargs=as_json_data(entry.get("env_kwargs") or {}, "env_kwargs"),
        hyperparameters=as_json_data(hyperparameters, "hyperparameters"),
        recipe=recipe,
    )
