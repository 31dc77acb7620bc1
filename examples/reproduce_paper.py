"""Reproduce the paper's experiments: train DQN, SafeDQN, DQN-X and SafeDQN-X, evaluate them on paired
scenarios, attack them, and write Table 1 and the figures (``make reproduce``).

    python examples/reproduce_paper.py                   # the default budget: about an hour on 2 CPU cores
    python examples/reproduce_paper.py --budget paper    # about 20,000 training episodes per model
    python examples/reproduce_paper.py --figures-only    # redraw results/figures from results/*.json

It is resumable: a finished run is skipped, and an interrupted one continues from its last
checkpoint (model and replay buffer, in results/checkpoints). Independent jobs run in parallel,
one per core. Outputs: results/table1.json, results/table1.md, results/runs/*.json (training
curves), results/attacks.json and results/figures/*.png.
"""

from __future__ import annotations

import argparse
import glob
import json
import multiprocessing as mp
import os
import time
from typing import Any

import freeflight
import numpy as np
from freeflight.recipes import EVAL_ENV_KWARGS, HYPERPARAMETERS, N_TRAIN_ENVS, TRAIN_ENV_KWARGS

RESULTS = os.environ.get("SAFEDQN_RESULTS", "results")
#: Training transitions (all envs together), seeds, and evaluation cadence of each budget.
BUDGETS = {
    "default": {"timesteps": 800_000, "seeds": [0, 1], "k_timesteps": 300_000, "eval_every": 100_000, "attack_scenarios": 200},
    "paper": {
        "timesteps": 1_600_000,
        "seeds": [0, 1, 2],
        "k_timesteps": 1_600_000,
        "eval_every": 200_000,
        "attack_scenarios": 500,
    },
    "smoke": {"timesteps": 20_000, "seeds": [0], "k_timesteps": 10_000, "eval_every": 10_000, "attack_scenarios": 20},
}
#: The paper's four models: fixed routes with the "global" state, or random 3-25 routes with the k = 3 nearest.
MODELS = {
    "DQN-5": {"algorithm": "DQN", "n_routes": 5, "observation": "global"},
    "DQN-10": {"algorithm": "DQN", "n_routes": 10, "observation": "global"},
    "SafeDQN-5": {"algorithm": "SafeDQN", "n_routes": 5, "observation": "global"},
    "SafeDQN-10": {"algorithm": "SafeDQN", "n_routes": 10, "observation": "global"},
    "DQN-X": {"algorithm": "DQN", "n_routes": (3, 25), "observation": "knn", "k_neighbors": 3},
    "SafeDQN-X": {"algorithm": "SafeDQN", "n_routes": (3, 25), "observation": "knn", "k_neighbors": 3},
}
PAPER_TABLE = {  # model, routes -> collision %, conflict %, max-step %, avg steps, score
    ("DQN", 5): (5.2, 1.69, 0.6, 207, 0.43),
    ("SafeDQN", 5): (3.0, 0.56, 2.8, 316, 0.65),
    ("DQN-X", 5): (7.0, 1.98, 0.2, 214, 0.32),
    ("SafeDQN-X", 5): (0.6, 0.29, 2.6, 321, 0.82),
    ("DQN", 10): (15.0, 5.52, 0.0, 203, -0.63),
    ("SafeDQN", 10): (11.8, 1.71, 3.8, 325, -0.02),
    ("DQN-X", 10): (11.8, 3.69, 0.0, 217, -0.23),
    ("SafeDQN-X", 10): (2.0, 1.02, 1.8, 316, 0.50),
}
#: The paired evaluation set: 500 cases with 5 routes and 500 with 10, the same for every model.
TABLE_SCENARIOS = {5: freeflight.paired_scenarios(500, 5, 100_000), 10: freeflight.paired_scenarios(500, 10, 200_000)}
CURVE_SCENARIOS = freeflight.paired_scenarios(100, 10, 300_000)
EPSILONS = [0.0, 0.01, 0.02, 0.03, 0.05, 0.1]
FREQUENCIES = [0.0, 0.1, 0.25, 0.5, 0.75, 1.0]
ST_FREQUENCIES = [0.05, 0.1, 0.25, 0.5, 0.75]


def read_json(path: str) -> Any:
    with open(path) as f:
        return json.load(f)


def write_json(path: str, data: Any) -> None:
    with open(path, "w") as f:
        json.dump(data, f, indent=1)


def env_kwargs(spec: dict[str, Any], train: bool) -> dict[str, Any]:
    kwargs = {
        "n_routes": spec["n_routes"],
        "observation": spec["observation"],
        **(TRAIN_ENV_KWARGS if train else EVAL_ENV_KWARGS),
    }
    if spec["observation"] == "knn":
        kwargs["k_neighbors"] = spec["k_neighbors"]
    return kwargs


def run_name(model: str, seed: int, k: int | None = None) -> str:
    return f"{model}{'' if k in (None, 3) else f'-k{k}'}-seed{seed}"


# ----------------------------------------------------------------------------- training (one job)
def train_job(job: dict[str, Any]) -> dict[str, Any]:
    """Train one model, checkpointing and evaluating on the 100 curve scenarios every ``eval_every``."""
    import torch as th
    from stable_baselines3 import DQN
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecMonitor

    from sb3_safedqn import SafeDQN
    from sb3_safedqn.evaluation import evaluate_safety

    th.set_num_threads(1)
    name, spec, seed, total, every = job["name"], job["spec"], job["seed"], job["timesteps"], job["eval_every"]
    cls = SafeDQN if spec["algorithm"] == "SafeDQN" else DQN
    done_path = os.path.join(RESULTS, "runs", f"{name}.json")
    if os.path.exists(done_path):
        return read_json(done_path)
    checkpoint = os.path.join(RESULTS, "checkpoints", name)
    partial_path = checkpoint + ".partial.json"
    train_env = VecMonitor(freeflight.FreeFlightVecEnv(N_TRAIN_ENVS, **env_kwargs(spec, train=True)))
    curve_routes = 10 if spec["observation"] == "knn" else spec["n_routes"]
    curve_env = freeflight.FreeFlightVecEnv(50, **env_kwargs({**spec, "n_routes": curve_routes}, train=False))
    curve_scenarios = freeflight.paired_scenarios(100, curve_routes, 300_000)
    if os.path.exists(partial_path):  # resume: the model, its replay buffer and the curve so far
        state = read_json(partial_path)
        model = cls.load(checkpoint + ".zip", env=train_env)
        model.load_replay_buffer(checkpoint + ".buffer.pkl")
    else:
        state = {"curve": [], "seconds": 0.0, "selected": None}
        model = cls("MlpPolicy", train_env, seed=seed, **HYPERPARAMETERS)
    progress = job.get("progress")

    class Checkpoints(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.last_report = self.last_eval = 0
            self.started = time.time()

        def _on_step(self) -> bool:
            steps = self.model.num_timesteps
            if progress is not None and steps - self.last_report >= 2000:
                progress.put(steps - self.last_report)
                self.last_report = steps
            if steps // every > self.last_eval // every or steps >= total:
                self.last_eval = steps
                metrics = evaluate_safety(self.model, curve_env, scenarios=curve_scenarios)
                state["curve"].append({"timesteps": steps, **metrics.as_dict()})
                # Keep the checkpoint with the best validation score (the curve scenarios are disjoint
                # from the test scenarios), as SB3's EvalCallback keeps its best model.
                if state["selected"] is None or metrics.mean_score > state["selected"]["mean_score"]:
                    state["selected"] = {"timesteps": steps, "mean_score": metrics.mean_score}
                    self.model.save(os.path.join(RESULTS, "checkpoints", f"{name}.selected.zip"))
                state["seconds"] += time.time() - self.started
                self.started = time.time()
                self.model.save(checkpoint + ".zip")
                self.model.save_replay_buffer(checkpoint + ".buffer.pkl")
                write_json(partial_path, state)
            return True

    callback = Checkpoints()
    callback.last_report = callback.last_eval = model.num_timesteps
    model.learn(total - model.num_timesteps, callback=callback, reset_num_timesteps=False)
    model.save(os.path.join(RESULTS, "checkpoints", f"{name}.last.zip"))
    result = {
        "name": name,
        "model": job["model"],
        "seed": seed,
        "k": job.get("k"),
        "timesteps": model.num_timesteps,
        "training_episodes": int(model._episode_num),
        "seconds": state["seconds"],
        "curve": state["curve"],
        "selected": state["selected"],
        "env": env_kwargs(spec, train=True),
        "hyperparameters": HYPERPARAMETERS,
    }
    write_json(done_path, result)
    for suffix in (".buffer.pkl", ".partial.json"):
        if os.path.exists(checkpoint + suffix):
            os.remove(checkpoint + suffix)
    return result


# ----------------------------------------------------------------------------- evaluation jobs
def load_model(name: str, algorithm: str, results: str | None = None) -> Any:
    """The run's selected checkpoint: the one with the best score on the validation (curve) scenarios."""
    from stable_baselines3 import DQN

    from sb3_safedqn import SafeDQN

    cls = SafeDQN if algorithm == "SafeDQN" else DQN
    return cls.load(os.path.join(results or RESULTS, "checkpoints", f"{name}.selected.zip"), device="cpu")


def table_job(job: dict[str, Any]) -> dict[str, Any]:
    """Evaluate one trained model on the paired 5- or 10-route scenarios; per-episode records kept for pooling."""
    import torch as th

    from sb3_safedqn.evaluation import evaluate_safety

    th.set_num_threads(1)
    spec = MODELS[job["model"]]
    model = load_model(job["name"], spec["algorithm"])
    venv = freeflight.FreeFlightVecEnv(100, **env_kwargs({**spec, "n_routes": job["routes"]}, train=False))
    metrics = evaluate_safety(model, venv, scenarios=TABLE_SCENARIOS[job["routes"]])
    records = metrics.records
    return {**job, "metrics": metrics.as_dict(), "records": dict(vars(records))}


def routes_job(job: dict[str, Any]) -> dict[str, Any]:
    """One X model on 100 scenarios with a given route count (the paper's Figure 4)."""
    import torch as th

    from sb3_safedqn.evaluation import evaluate_safety

    th.set_num_threads(1)
    spec = MODELS[job["model"]]
    model = load_model(job["name"], spec["algorithm"])
    venv = freeflight.FreeFlightVecEnv(100, **env_kwargs({**spec, "n_routes": job["routes"]}, train=False))
    metrics = evaluate_safety(model, venv, scenarios=freeflight.paired_scenarios(job["scenarios"], job["routes"], 500_000))
    return {**job, "metrics": metrics.as_dict()}


def attack_job(job: dict[str, Any]) -> dict[str, Any]:
    """One attacked (or clean) evaluation on 10-route scenarios."""
    import torch as th

    from sb3_safedqn.attacks import FGSM, Always, StrategicallyTimed, Uniform, VecAttack
    from sb3_safedqn.evaluation import evaluate_safety

    th.set_num_threads(1)
    spec = MODELS[job["model"]]
    model = load_model(job["name"], spec["algorithm"])
    venv = freeflight.FreeFlightVecEnv(100, **env_kwargs({**spec, "n_routes": 10}, train=False))
    timing = {
        "always": lambda: Always(),
        "uniform": lambda: Uniform(job["value"]),
        "st": lambda: StrategicallyTimed(job["value"]),
    }[job["timing"]]()
    env = VecAttack(venv, model, FGSM(job["epsilon"]), timing=timing, target=job["target"], seed=0)
    scenarios = freeflight.paired_scenarios(job["scenarios"], 10, 400_000)
    metrics = evaluate_safety(model, env, scenarios=scenarios)
    preference = None
    if job.get("probe_preferences"):
        probe = VecAttack(
            freeflight.FreeFlightVecEnv(100, **env_kwargs({**spec, "n_routes": 10}, train=False)),
            model,
            FGSM(0.0),
            timing=Always(),
            target=job["target"],
        )
        values = []
        obs = probe.reset()
        for _ in range(60):
            actions, _ = model.predict(obs, deterministic=True)
            obs, _, _, infos = probe.step(actions)
            values += [info["attack"]["preference"] for info in infos]
        preference = values
    return {**job, "metrics": metrics.as_dict(), "preferences": preference}


# ----------------------------------------------------------------------------- orchestration
def set_results_folder(folder: str) -> None:
    global RESULTS
    RESULTS = folder
    os.environ["SAFEDQN_RESULTS"] = folder  # spawned workers read it back when they import this module


def run_pool(function: Any, jobs: list[dict[str, Any]], processes: int, label: str, total_units: int | None = None) -> list:
    from tqdm import tqdm

    if not jobs:
        return []
    context = mp.get_context("spawn")
    with context.Manager() as manager:
        queue = manager.Queue() if total_units else None
        for job in jobs:
            job["progress"] = queue
        with context.Pool(processes) as pool:
            pending = pool.map_async(function, jobs)
            bar = tqdm(total=total_units or len(jobs), desc=label, unit=" steps" if total_units else " jobs", smoothing=0.05)
            while not pending.ready():
                pending.wait(1.0)
                if queue is not None:
                    while not queue.empty():
                        bar.update(queue.get())
            results = pending.get()
            bar.update(bar.total - bar.n)
            bar.close()
    for job in jobs:
        job.pop("progress", None)
    return results


def pooled_row(model: str, routes: int, evaluations: list[dict[str, Any]], budget: str, seeds: list[int]) -> dict[str, Any]:
    """One Table 1 row: episodes pooled over seeds (bootstrap CIs over all of them) plus the IQM over seeds."""
    from sb3_safedqn.evaluation import EpisodeRecords, interquartile_mean, summarize

    pooled = EpisodeRecords()
    for evaluation in evaluations:
        for key, values in evaluation["records"].items():
            getattr(pooled, key).extend(values)
    metrics = summarize(pooled)
    per_seed = [e["metrics"] for e in evaluations]
    conflict = np.asarray(pooled.conflict_steps, float)
    paper_scale_score = float(
        np.mean(
            np.asarray(pooled.success, float)
            - np.asarray(pooled.collision, float)
            - 0.1 * conflict
            - 0.0001 * (np.asarray(pooled.env_steps, float) - conflict)
        )
    )
    row = {
        "model": model,
        "routes": routes,
        "seeds": seeds,
        "episodes": metrics.episodes,
        "budget": budget,
        "collision_rate": metrics.collision_rate,
        "conflict_rate": metrics.conflict_rate,
        "max_step_rate": metrics.max_step_rate,
        "avg_steps": metrics.mean_steps,
        "avg_score": metrics.mean_score,
        "avg_score_paper_scale": paper_scale_score,
        "success_rate": metrics.success_rate,
        "ci": {k: list(v) for k, v in metrics.ci.items()},
        "iqm_over_seeds": {
            name: interquartile_mean([m[name] for m in per_seed])
            for name in ("collision_rate", "conflict_rate", "max_step_rate", "success_rate", "mean_score")
        },
        "per_seed": per_seed,
    }
    return row


def write_table(rows: list[dict[str, Any]], budget: str, runs: list[dict[str, Any]]) -> None:
    write_json(os.path.join(RESULTS, "table1.json"), rows)
    lines = [
        "# Table 1: ours beside the paper's",
        "",
        f"Budget `{budget}`: {BUDGETS[budget]['timesteps']:,} training transitions per model "
        f"(mean {np.mean([r['training_episodes'] for r in runs if r.get('k') in (None, 3)]):,.0f} training episodes), "
        "each evaluated at its checkpoint with the best score on 100 validation scenarios (seeds 300000+), "
        f"seeds {BUDGETS[budget]['seeds']}. Every model meets the same 500 scenarios with 5 routes and 500 with 10 "
        "(seeds 100000-100499 and 200000-200499); rates pool the episodes of all seeds, with 95% bootstrap intervals.",
        "Training settings: `freeflight.recipes` (relative positions, progress shaping and the paper-scale conflict",
        "penalty during training; see docs/reproduction.md). Scores use the env's default reward (-0.5 per env step",
        "in conflict); `score*` uses the paper's scale (-0.1 per env step in conflict).",
        "",
        "| Model | Collision (ours) | paper | Conflict (ours) | paper | Max-step (ours) | paper | Avg steps (ours) | paper "
        "| Score (ours) | score* | paper | Success (ours) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        paper = PAPER_TABLE[(row["model"], row["routes"])]
        ci = row["ci"]
        label = f"{row['model']}{'' if row['model'].endswith('X') else '-'}{row['routes']}"
        low, high = (100 * bound for bound in ci["collision_rate"])
        cells = [
            label,
            f"{100 * row['collision_rate']:.1f}% [{low:.1f}, {high:.1f}]",
            f"{paper[0]:.1f}%",
            f"{100 * row['conflict_rate']:.2f}%",
            f"{paper[1]:.2f}%",
            f"{100 * row['max_step_rate']:.1f}%",
            f"{paper[2]:.1f}%",
            f"{row['avg_steps']:.0f}",
            f"{paper[3]}",
            f"{row['avg_score']:.2f}",
            f"{row['avg_score_paper_scale']:.2f}",
            f"{paper[4]:.2f}",
            f"{100 * row['success_rate']:.1f}%",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Per-seed interquartile means and per-seed values are in results/table1.json.", ""]
    analysis = os.path.join(RESULTS, "analysis.md")
    if os.path.exists(analysis):
        with open(analysis) as f:
            lines += [f.read()]
    with open(os.path.join(RESULTS, "table1.md"), "w") as f:
        f.write("\n".join(lines) + "\n")


def attack_plan(budget: dict[str, Any]) -> list[dict[str, Any]]:
    seed = budget["seeds"][0]
    jobs: list[dict[str, Any]] = []

    def job(model: str, target: str, timing: str, epsilon: float, value: float | None = None, **extra: Any) -> None:
        jobs.append(
            {
                "model": model,
                "name": run_name(model, seed),
                "target": target,
                "timing": timing,
                "epsilon": epsilon,
                "value": value,
                "scenarios": budget["attack_scenarios"],
                **extra,
            }
        )

    for model in ("SafeDQN-10", "SafeDQN-X"):
        for target in ("goal", "safety"):
            for epsilon in EPSILONS:
                job(model, target, "always", epsilon, figure="epsilon")
            for frequency in FREQUENCIES:
                job(model, target, "uniform", 0.03, frequency, figure="frequency")
    for model, target in (
        ("SafeDQN-X", "safety"),
        ("SafeDQN-X", "goal"),
        ("SafeDQN-10", "safety"),
        ("DQN-10", "total"),
        ("DQN-X", "total"),
    ):
        job(model, target, "always", 0.0, figure="probe", probe_preferences=True)
    return jobs


def strategic_plan(budget: dict[str, Any], probes: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """ST attacks with beta set from each model's clean preferences, for a spread of attack frequencies."""
    jobs = []
    for probe in probes:
        preferences = np.asarray(probe["preferences"])
        for frequency in ST_FREQUENCIES:
            beta = float(np.quantile(preferences, 1 - frequency))
            jobs.append(
                {
                    **{k: probe[k] for k in ("model", "name", "target", "scenarios")},
                    "timing": "st",
                    "epsilon": 0.03,
                    "value": beta,
                    "figure": "st",
                    "nominal_frequency": frequency,
                }
            )
        jobs.append(
            {
                **{k: probe[k] for k in ("model", "name", "target", "scenarios")},
                "timing": "st",
                "epsilon": 0.03,
                "value": 0.005,
                "figure": "st",
                "nominal_frequency": None,
            }
        )
    return jobs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--budget", choices=sorted(BUDGETS), default="default")
    parser.add_argument("--processes", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--figures-only", action="store_true", help="redraw the figures from the saved results")
    parser.add_argument("--results", default=RESULTS, help="output folder")
    args = parser.parse_args()
    set_results_folder(args.results)
    for folder in ("runs", "checkpoints", "figures"):
        os.makedirs(os.path.join(RESULTS, folder), exist_ok=True)
    import paper_figures

    if args.figures_only:  # redraw the figures and rewrite table1.md (with results/analysis.md) from the saved results
        runs = [read_json(path) for path in sorted(glob.glob(os.path.join(RESULTS, "runs", "*.json")))]
        rows = read_json(os.path.join(RESULTS, "table1.json"))
        write_table(rows, rows[0]["budget"], runs)
        paper_figures.draw_all(RESULTS)
        return
    budget = BUDGETS[args.budget]
    started = time.time()

    # 1. Training: the four models on their routes, every seed; SafeDQN-X also for k = 1..5 (curves).
    jobs = [
        {
            "name": run_name(model, seed),
            "model": model,
            "spec": spec,
            "seed": seed,
            "timesteps": budget["timesteps"],
            "eval_every": budget["eval_every"],
        }
        for seed in budget["seeds"]
        for model, spec in MODELS.items()
    ]
    for k in (1, 2, 4, 5):
        spec = {**MODELS["SafeDQN-X"], "k_neighbors": k}
        jobs.append(
            {
                "name": run_name("SafeDQN-X", budget["seeds"][0], k),
                "model": "SafeDQN-X",
                "spec": spec,
                "k": k,
                "seed": budget["seeds"][0],
                "timesteps": budget["k_timesteps"],
                "eval_every": budget["k_timesteps"] // 6,
            }
        )
    todo = [job for job in jobs if not os.path.exists(os.path.join(RESULTS, "runs", f"{job['name']}.json"))]
    run_pool(train_job, todo, args.processes, "training", total_units=sum(job["timesteps"] for job in todo))
    runs = [read_json(os.path.join(RESULTS, "runs", f"{job['name']}.json")) for job in jobs]

    # 2. Table 1: every model and seed on the same 500 + 500 scenarios.
    evaluation_jobs = []
    for model, spec in MODELS.items():
        for routes in (5, 10) if spec["observation"] == "knn" else (spec["n_routes"],):
            evaluation_jobs += [{"model": model, "name": run_name(model, seed), "routes": routes} for seed in budget["seeds"]]
    evaluations = run_pool(table_job, evaluation_jobs, args.processes, "table 1")
    rows = []
    for routes in (5, 10):
        for model, label in (("DQN", "DQN"), ("SafeDQN", "SafeDQN"), ("DQN-X", "DQN-X"), ("SafeDQN-X", "SafeDQN-X")):
            key = model if model.endswith("X") else f"{model}-{routes}"
            matching = [e for e in evaluations if e["model"] == key and e["routes"] == routes]
            rows.append(pooled_row(label, routes, matching, args.budget, budget["seeds"]))
    write_table(rows, args.budget, runs)

    # 3. Figure 4: DQN-X and SafeDQN-X over 3..25 routes.
    routes_jobs = [
        {
            "model": model,
            "name": run_name(model, budget["seeds"][0]),
            "routes": routes,
            "scenarios": budget["attack_scenarios"] // 2,
        }
        for model in ("DQN-X", "SafeDQN-X")
        for routes in range(3, 26, 2)
    ]
    write_json(os.path.join(RESULTS, "routes.json"), run_pool(routes_job, routes_jobs, args.processes, "route counts"))

    # 4. Attacks on 10-route scenarios: uniform against epsilon and frequency, then strategically timed.
    attacks = run_pool(attack_job, attack_plan(budget), args.processes, "attacks")
    probes = [a for a in attacks if a["figure"] == "probe"]
    attacks += run_pool(attack_job, strategic_plan(budget, probes), args.processes, "strategic attacks")
    for attack in attacks:
        attack.pop("preferences", None)
    write_json(os.path.join(RESULTS, "attacks.json"), attacks)

    # 5. Figures (also: python examples/reproduce_paper.py --figures-only).
    paper_figures.draw_all(RESULTS)
    print(f"done in {(time.time() - started) / 60:.1f} min; see {RESULTS}/table1.md and {RESULTS}/figures/")


if __name__ == "__main__":
    main()
