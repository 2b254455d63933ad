"""`pwconvert compare`: PW-Net against the paper's baselines, each trained `runs` times and scored on the same episodes.

The black box's data is collected once (as `wrap` does); every method trains on it with run seed
`training.seed + r`; in run r every method, and the black box, plays episodes seeded `EVALUATION_SEED + 1000 r + k`.
A row reports the mean over runs of each run's mean reward, with its standard error across runs, and the fidelity
to the black box on the states the method visits (accuracy, or MSE in the action's units), likewise.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from pwconvert.baselines import METHODS, Setting
from pwconvert.errors import ManifestError
from pwconvert.manifest import load_manifest
from pwconvert.pipeline.collect import labelled, mean_se_std, run_episodes
from pwconvert.pipeline.envs import make_env, spaces_of
from pwconvert.pipeline.select import check_manifest
from pwconvert.pipeline.train import split_rows
from pwconvert.progress import Progress

EVALUATION_SEED = 5_000_000


def _mean_se(values: list[float]) -> dict[str, float]:
    mean, se, _ = mean_se_std(values)
    return {"mean": mean, "se": se, "runs": [float(v) for v in values]}


def compare(
    agent: str | Path,
    manifest_path: str | Path,
    methods: list[str] | None = None,
    runs: int = 5,
    episodes: int = 30,
    trust: bool = False,
    vecnormalize: str | Path | None = None,
    show_progress: bool = False,
) -> dict[str, Any]:
    """The comparison as JSON-ready data: one row per method, the black box first."""
    from pwconvert.agents import load_black_box
    from pwconvert.pipeline.load import check_against_env
    from pwconvert.pipeline.sources import collect_black_box

    methods = methods or list(METHODS)
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ManifestError(f"--methods: unknown {', '.join(unknown)}; choose from {', '.join(METHODS)}.")
    manifest = load_manifest(manifest_path)
    env = make_env(manifest.env)
    observation, space = spaces_of(env, manifest.env)
    env.close()
    check_manifest(manifest, observation, space)
    black_box = load_black_box(agent, manifest.agent, observation, trust, vecnormalize, env=manifest.env)
    check_against_env(black_box, manifest, observation, space)
    actions = black_box.action_map(space)
    data = collect_black_box(black_box, manifest, actions, show_progress)
    splits = split_rows(data.episode, manifest.training.holdout, manifest.training.validation, manifest.training.seed)
    prototypes = manifest.prototypes
    weights = np.zeros((space.size, len(prototypes)), np.float32)
    for j, (action, proto) in enumerate(prototypes):
        weights[action, j] = proto.weight
    setting = Setting(manifest, observation, black_box, actions, data, splits, weights, np.array([a for a, _ in prototypes]))
    metric = "accuracy" if space.discrete else "mse"
    seeds = [EVALUATION_SEED + 1000 * r for r in range(runs)]
    rows = []
    with Progress("comparing", total=runs * (len(methods) + 1), enabled=show_progress) as bar:
        explore = manifest.evaluation.epsilon  # every method and the black box meet the same random actions
        expert = [run_episodes(manifest.env, lambda obs: black_box.act(obs, actions), seed=s, episodes=episodes, num_envs=16, keep_obs=False, epsilon=explore)
                  for s in seeds]
        bar.advance(runs)
        rows.append({"method": "black-box", "label": "Black box", "reward": _mean_se([e.return_stats()["mean"] for e in expert]), "fidelity": None, "seconds": None})
        for name in methods:
            label, train = METHODS[name]
            rewards, fidelity, started = [], [], time.perf_counter()
            for r, seed in enumerate(seeds):
                policy = labelled(train(setting, manifest.training.seed + r), black_box, actions)
                visited = run_episodes(manifest.env, policy, seed=seed, episodes=episodes, num_envs=16, keep_obs=False, epsilon=explore)
                rewards.append(visited.return_stats()["mean"])
                fidelity.append(space.fidelity(visited.actions, visited.extras["reference"]))
                bar.advance(1)
            rows.append({"method": name, "label": label, "reward": _mean_se(rewards), "fidelity": _mean_se(fidelity), "seconds": time.perf_counter() - started})
    return {
        "env": manifest.env.id,
        "agent": Path(agent).name,
        "manifest": Path(manifest_path).name,
        "runs": runs,
        "episodes": episodes,
        "evaluation_seeds": seeds,
        "metric": metric,
        "data": {"episodes": int(len(data.episode_seeds)), "states": len(data), "train": len(splits.train)},
        "rows": rows,
    }


def markdown_table(result: dict[str, Any]) -> str:
    """The paper's table: reward mean +/- SE and accuracy (or MSE) mean +/- SE, per method."""
    metric = result["metric"]
    head = "Accuracy (%)" if metric == "accuracy" else "MSE"
    lines = [f"| Method | Reward | {head} |", "|---|---|---|"]
    for row in result["rows"]:
        reward = f"{row['reward']['mean']:.2f} ± {row['reward']['se']:.2f}"
        fid = row["fidelity"]
        if fid is None:
            shown = "N/A"
        elif metric == "accuracy":
            shown = f"{100 * fid['mean']:.2f} ± {100 * fid['se']:.2f}"
        else:
            shown = f"{fid['mean']:.4g} ± {fid['se']:.2g}"
        lines.append(f"| {row['label']} | {reward} | {shown} |")
    return "\n".join(lines) + "\n"
