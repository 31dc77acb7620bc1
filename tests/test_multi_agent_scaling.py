"""The scaling study (experiments.studies.multi_agent_scaling): its training specs, a training env curriculum
and milestone checkpoints in the training job, and every stage end to end on a tiny budget."""

from __future__ import annotations

import dataclasses
import json
import os

import pytest
from stable_baselines3.common.callbacks import BaseCallback

from experiments.jobs.records import ResultsLayout, milestone_checkpoint, read_json
from experiments.jobs.runner import LocalBackend
from experiments.jobs.specs import EvalSpec, ScenarioSet, TrainSpec, spec_from_dict, spec_key, spec_to_dict
from experiments.jobs.training import train
from experiments.studies import STUDIES, multi_agent_scaling
from experiments.studies.study import run
from sb3_safedqn import SafeDQN
from sb3_safedqn.common.neighbour_attention import NeighbourAttentionExtractor
from sb3_safedqn.common.resume import continuation_seed
from tests.callbacks import Interrupt, InterruptAfter
from tests.test_experiments import one_torch_thread, study_args  # noqa: F401 (a fixture)

TINY = {"learning_starts": 32, "buffer_size": 2000, "batch_size": 16, "gradient_steps": 1}


def test_the_study_trains_each_model_at_20_aircraft_with_its_observation_curriculum_and_budget():
    specs = multi_agent_scaling.training_specs((0, 1, 2), list(multi_agent_scaling.MODELS))
    by_name = {s.name: s for s in specs}
    assert len(specs) == 15 and all(s.env_kwargs["n_aircraft"] == 20 and s.n_envs == 40 for s in specs)
    assert [s.tags["model"] for s in specs[-3:]] == ["SafeDQN-X-attn-long"] * 3  # the long runs last
    knn, attention = by_name["MAS-SafeDQN-X-knn-seed0"], by_name["MAS-SafeDQN-X-attn-seed0"]
    assert knn.env_kwargs["k_neighbors"] == 3 and not knn.env_kwargs.get("neighbour_mask")
    assert attention.env_kwargs["k_neighbors"] == 16 and attention.env_kwargs["neighbour_mask"] is True
    extractor = attention.hyperparameters["policy_kwargs"]
    assert extractor["features_extractor_class"] == "NeighbourAttentionExtractor"
    assert extractor["features_extractor_kwargs"] == {"n_neighbours": 16, "neighbour_dim": 4}
    assert "safety_threshold" not in attention.hyperparameters  # the library's default rule
    dueling = by_name["MAS-DQN-X-dueling-attn-seed0"]
    assert (dueling.algorithm, dueling.policy, dueling.env_kwargs) == ("DQN", "DuelingMlpPolicy", attention.env_kwargs)
    curriculum = by_name["MAS-SafeDQN-X-attn-curriculum-seed0"].curriculum
    assert curriculum == [[0, {"n_aircraft": 5}], [200_000, {"n_aircraft": 10}], [400_000, {"n_aircraft": 20}]]
    long = by_name["MAS-SafeDQN-X-attn-long-seed0"]
    assert (long.timesteps, long.eval_every, long.milestones) == (4_000_000, 200_000, [1_000_000, 2_000_000])
    assert attention.timesteps == 1_000_000 and attention.curriculum is None and attention.milestones == []
    with pytest.raises(ValueError, match="multiple of 400 transitions"):
        multi_agent_scaling.training_specs((0,), ["SafeDQN-X-knn"], timesteps=1000)


def curriculum_spec(**overrides) -> TrainSpec:
    """Multi-agent SafeDQN with the attention observation on 8 rows: 2, then 4, then 8 aircraft per airspace
    (the spec's own), kept at 128 transitions."""
    env = {"n_aircraft": 8, "n_routes": 0, "k_neighbors": 4, "neighbour_mask": True, "relative_positions": True}
    policy = {"features_extractor_class": "NeighbourAttentionExtractor",
              "features_extractor_kwargs": {"n_neighbours": 4, "neighbour_dim": 4}, "net_arch": [16]}  # fmt: skip
    spec = TrainSpec(
        "MAS-curriculum-seed0", "SafeDQN", 256, 0, env, {**TINY, "policy_kwargs": policy}, ScenarioSet(8, None, 40),
        64, n_envs=8, vec_env="experiments.jobs.vec_envs:aircraft_rows", validation_n_envs=8,
        curriculum=[[0, {"n_aircraft": 2}], [96, {"n_aircraft": 4}], [192, {}]], milestones=[128],
    )  # fmt: skip
    return dataclasses.replace(spec, **overrides)


class AircraftAtStart(BaseCallback):
    """Records the aircraft per airspace of the env that training starts (or resumes) in."""

    def _on_training_start(self) -> None:
        self.aircraft = self.model.env.get_attr("n_aircraft", 0)[0]

    def _on_step(self) -> bool:
        return True


def test_a_run_trains_through_its_curriculum_keeps_its_milestones_and_resumes_in_its_stage(tmp_path):
    spec = curriculum_spec()
    assert spec_from_dict(json.loads(json.dumps(spec_to_dict(spec)))) == spec
    # Specs without either field read (and digest) as before the fields existed.
    plain = curriculum_spec(curriculum=None, milestones=[])
    assert not {"curriculum", "milestones"} & set(spec_to_dict(plain)) and spec_key(plain) != spec_key(spec)
    whole = train(spec, str(tmp_path / "whole"))
    layout = ResultsLayout(str(tmp_path / "whole"))
    kept = SafeDQN.load(layout.checkpoint(spec.name, milestone_checkpoint(128)), device="cpu")
    assert kept.num_timesteps == 128 and isinstance(kept.policy.q_net.features_extractor, NeighbourAttentionExtractor)
    # Interrupted in the middle stage, it resumes there (4 aircraft per airspace, not the spec's 8), and two
    # runs interrupted at the same point go on identically.
    resumed = []
    for folder in ("cut", "cut-again"):
        cut = str(tmp_path / folder)
        with pytest.raises(Interrupt):
            train(spec, cut, callback=InterruptAfter(128))
        assert read_json(os.path.join(ResultsLayout(cut).work_dir(spec.name), "state.json"))["timesteps"] == 128
        start = AircraftAtStart()
        resumed.append(train(spec, cut, callback=start))
        assert start.aircraft == 4
        assert os.path.exists(ResultsLayout(cut).checkpoint(spec.name, "t128"))
    assert json.dumps(resumed[0]["curve"][:2]) == json.dumps(whole["curve"][:2])
    assert [p["timesteps"] for p in resumed[0]["curve"]] == [64, 128, 192, 256]
    assert json.dumps(resumed[0]["curve"]) == json.dumps(resumed[1]["curve"])
    evaluation = EvalSpec(spec.name, "SafeDQN", spec.validation_env_kwargs, ScenarioSet(2, None, 7), checkpoint="t128")
    assert spec_from_dict(spec_to_dict(evaluation)) == evaluation


def test_a_curriculum_stage_that_cannot_replace_the_env_fails_when_the_job_starts(tmp_path):
    for stage, message in (({"n_aircraft": 3}, "multiple of n_aircraft"), ({"k_neighbors": 2}, "observation space")):
        spec = curriculum_spec(curriculum=[[0, {}], [64, stage]])
        with pytest.raises(ValueError, match=message):
            train(spec, str(tmp_path / "bad"), callback=InterruptAfter(0))


def test_a_continued_runs_env_seed_is_its_own_and_clear_of_the_evaluation_seeds():
    seeds = [continuation_seed(seed, t) for seed in (0, 1) for t in (100_000, 200_000)]
    assert seeds == [continuation_seed(seed, t) for seed in (0, 1) for t in (100_000, 200_000)]
    assert len(set(seeds)) == 4 and all(0 <= s < 2**31 and not 100_000 <= s < 400_000 for s in seeds)


@pytest.mark.parametrize(
    "fields, message",
    [
        ({"curriculum": [[64, {"n_aircraft": 2}]]}, "must start at 0 and increase"),
        ({"curriculum": [[0, {}], [256, {}]]}, "all below timesteps"),
        ({"curriculum": [[0, {}], [100, {}]]}, "multiples of n_envs"),
        ({"curriculum": [[0, 2]]}, "first transition, env settings"),
        ({"curriculum": [[0, {}]], "warm_start": {"run": "natural-seed0"}, "hyperparameters": {}}, "has no curriculum"),
        ({"milestones": [100]}, "multiples of eval_every"),
        ({"milestones": [128, 64]}, "distinct increasing"),
        ({"milestones": [512]}, r"in \(0, timesteps=256\]"),
    ],
)
def test_bad_curricula_and_milestones_are_refused_with_what_was_expected(fields, message):
    with pytest.raises(ValueError, match=message):
        curriculum_spec(**fields)
    with pytest.raises(ValueError, match="a run's milestone 't<transitions>'"):
        EvalSpec("r", "SafeDQN", {}, ScenarioSet(2, None, 7), checkpoint="t0")


def test_every_stage_of_the_scaling_study_on_a_tiny_budget(tmp_path, monkeypatch):
    # One validation airspace, a tiny replay warm-up and flights of at most 100 env steps (an untrained
    # model holds until the step limit), so that the runs and evaluations take seconds.
    monkeypatch.setattr(multi_agent_scaling, "VALIDATION_AIRSPACES", (1, 30_000))
    for name, model in multi_agent_scaling.MODELS.items():
        short, hyperparameters = {**model.env, "max_steps": 100}, {**model.hyperparameters, **TINY}
        tiny = dataclasses.replace(model, env=short, hyperparameters=hyperparameters)
        monkeypatch.setitem(multi_agent_scaling.MODELS, name, tiny)
    results = str(tmp_path / "results")
    models = ["SafeDQN-X-attn", "SafeDQN-X-attn-long"]
    argv = ["--results", results, "--report", results, "--timesteps", "400", "--long-timesteps", "800", "--scenarios", "2",
            "--aircraft", "5", "20", "--seeds", "0", "1", "--reps", "50", "--models", *models]  # fmt: skip
    args = study_args("multi_agent_scaling", *argv)
    with LocalBackend(processes=1, progress=False) as backend:
        written = run(STUDIES["multi_agent_scaling"], args, backend)
    assert {os.path.basename(p) for p in written} >= {"multi_agent_scaling.json", "multi_agent_scaling.md"}
    data = read_json(os.path.join(results, "multi_agent_scaling.json"))
    flown = {(e["model"], e["seed"], e["aircraft"]) for e in data["entries"]}
    assert ("heuristic pilot", None, 50) not in flown and ("heuristic pilot", None, 20) in flown
    assert {(m, s, n) for m in models for s in (0, 1) for n in (5, 20)} <= flown
    assert all(e["flights"] == 2 * e["aircraft"] for e in data["entries"])
    assert all(e["seconds_per_1000_agent_steps"]["cpu"] > 0 for e in data["entries"])
    pairs = {(c["aircraft"], c["model"], c["baseline"]) for c in data["cross_seed"]}
    assert pairs == {(n, "SafeDQN-X-attn-long", "SafeDQN-X-attn") for n in (5, 20)}
    assert all(not row["testable"] for c in data["cross_seed"] for row in c["probability_of_improvement"])  # 2 vs 2
    assert [(e["seed"], e["transitions"], e["checkpoint"]) for e in data["budget_points"]] == [
        (seed, t, c) for seed in (0, 1) for t, c in ((200, "t200"), (400, "t400"), (800, "last"))
    ]
    attacked = [e for e in data["attacked"] if e["attack"]["flights"] == "attacked aircraft"]
    assert len(attacked) == 4 and all(e["flights"] == 2 for e in attacked)  # aircraft 0 of each of the 2 airspaces
    with open(os.path.join(results, "multi_agent_scaling.md")) as f:
        markdown = f.read()
    assert "not testable at 5% (2 vs 2 seeds)" in markdown and "| SafeDQN-X-attn-long | 0 | 800 | last |" in markdown
    assert os.path.exists(os.path.join(results, "figures", "multi_agent_scaling.png"))
