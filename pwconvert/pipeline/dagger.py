"""DAgger for the wrapper (Ross et al., 2011): let it drive, have the black box label what it visits, retrain.

Imitation on the black box's own states leaves the wrapper unsure on the states its own small errors lead to, and
those errors compound once it drives (most of all for value-based agents, whose action values are often near-tied).
Each round the current wrapper plays fresh episodes, its on-policy agreement is measured on them before they are
trained on, and they join the training (and validation) data; the heads continue from where they were. Rounds are
compared by the mean of their episodes' agreements (fidelity.per_episode), so that one long episode does not decide
them. Rounds stop once agreement has not improved for `training.dagger_patience` rounds in a row, and the most
faithful wrapper measured is kept. A round's few episodes make its measurement noisy: one dip is not the end, and a
gain counts only when it is larger than the noise (fidelity.improved), so a wrapper already as faithful as can be
measured does not keep retraining on chance gains. The held-out black-box episodes are never trained on, so the
held-out figures and the export check stay honest.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch

from pwconvert.agents import BlackBox
from pwconvert.manifest import Manifest
from pwconvert.pipeline.actions import ActionMap
from pwconvert.pipeline.collect import Policy, run_episodes
from pwconvert.pipeline.fidelity import better, improved, on_policy, per_episode
from pwconvert.pipeline.model import ExportedPolicy, PWNet
from pwconvert.pipeline.train import Splits, TrainResult, train_pwnet
from pwconvert.progress import Progress

SEED_OFFSET = 200_000
"""Round r's episodes are seeded from data.seed + SEED_OFFSET + r * ROUND_SEEDS: apart from the data's and evaluation's."""
ROUND_SEEDS = 10_000


@dataclass
class DaggerResult:
    trained: TrainResult
    """The most faithful wrapper measured."""
    rounds: list[dict[str, Any]] = field(default_factory=list)
    """Per measurement: the round, its wrapper's on-policy fidelity (pooled over states, and `per_episode`, the one
    rounds are compared by), the states it added, its mean reward."""
    kept: int = 0
    """The round whose wrapper was kept (0: the first fit)."""


def episodes_per_round(manifest: Manifest) -> int:
    if manifest.training.dagger_episodes is not None:
        return manifest.training.dagger_episodes
    return max(4, manifest.data.episodes) if manifest.data.episodes is not None else 10


def wrapper_policy(model: PWNet, black_box: BlackBox, actions: ActionMap) -> Policy:
    """The torch wrapper on the black box's latents, with the black box's own action kept as the label."""
    policy = ExportedPolicy(model, actions).eval()

    def act(obs: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        reference, extras = black_box.act(obs, actions)
        with torch.no_grad():
            ours = policy.reference(torch.as_tensor(extras["latents"]))[0].numpy()
        return ours, {"latents": extras["latents"], "reference": reference, "reference_outputs": extras["outputs"]}

    return act


def dagger(
    first: TrainResult,
    prototype_latents: np.ndarray,
    weights: np.ndarray,
    activations: tuple[str, ...],
    latents: np.ndarray,
    targets: np.ndarray,
    splits: Splits,
    manifest: Manifest,
    black_box: BlackBox,
    actions: ActionMap,
    show_progress: bool = False,
    agent_values: np.ndarray | None = None,
    on_measured: Callable[[int, TrainResult], None] | None = None,
) -> DaggerResult:
    """Up to `training.dagger` rounds of drive, label, aggregate and retrain after the first fit.

    `agent_values`: the black box's action values on the data (value-based agents), extended with theirs on the
    visited states, for the heads to learn as the first fit did. `on_measured(round, wrapper)` is called with each
    wrapper once its round has measured it, the ones not kept included (bench_dagger evaluates every one)."""
    config = manifest.training
    if config.dagger == 0:
        return DaggerResult(first)
    per_round = episodes_per_round(manifest)
    rng = np.random.default_rng(config.seed)
    current, best, best_score, best_se, misses = first, first, None, 0.0, 0
    result = DaggerResult(first)
    train_rows, val_rows = [splits.train], [splits.val]
    with Progress("DAgger", total=(config.dagger + 1) * per_round, enabled=show_progress) as bar:
        for round_ in range(config.dagger + 1):
            seed = manifest.data.seed + SEED_OFFSET + round_ * ROUND_SEEDS
            visited = run_episodes(manifest.env, wrapper_policy(current.model, black_box, actions), seed=seed, episodes=per_round,
                                   num_envs=manifest.data.num_envs, progress=bar, keep_obs=False, epsilon=manifest.data.epsilon,
                                   processes=manifest.data.processes)
            score = on_policy(actions.space, visited.actions, visited.extras["reference"], visited.extras["reference_outputs"], black_box.q_values,
                              visited.episode)
            measured = per_episode(actions.space, visited.actions, visited.extras["reference"], visited.episode)
            stats = visited.return_stats()
            result.rounds.append({"round": round_, **score, "per_episode": measured, "episodes": per_round,
                                  "reward": None if stats is None else stats["mean"]})
            if on_measured is not None:
                on_measured(round_, current)
            metric = score["metric"]
            misses = 0 if improved(metric, measured["value"], measured["se"], best_score, best_se) else misses + 1
            if better(metric, measured["value"], best_score):
                best, best_score, best_se, result.kept = current, measured["value"], measured["se"], round_
            if misses >= config.dagger_patience or round_ == config.dagger or (metric == "accuracy" and best_score == 1.0):
                break
            new = len(latents) + np.arange(len(visited))
            latents = np.concatenate([latents, visited.extras["latents"]])
            targets = np.concatenate([targets, actions.normalized(visited.extras["reference"])])
            if agent_values is not None:
                agent_values = np.concatenate([agent_values, visited.extras["reference_outputs"]])
            val_episodes = _validation_episodes(per_round, config.validation, rng)
            in_val = np.isin(visited.episode, val_episodes)
            train_rows.append(new[~in_val])
            val_rows.append(new[in_val])
            aggregated = Splits(np.concatenate(train_rows), np.concatenate(val_rows), splits.test, splits.unit)
            current = train_pwnet(prototype_latents, weights, activations, latents, targets, aggregated, replace(config, seed=config.seed + round_ + 1), actions,
                                  start=current.model, agent_values=agent_values)
            result.rounds[-1]["train_seconds"] = current.seconds
    result.trained = best
    return result


def _validation_episodes(count: int, share: float, rng: np.random.Generator) -> np.ndarray:
    """Which of a round's episodes validate rather than train (as many as the data's validation share, one at least)."""
    n = int(round(share * count))
    if share > 0 and n == 0 and count >= 3:
        n = 1
    return rng.permutation(count)[:n]
