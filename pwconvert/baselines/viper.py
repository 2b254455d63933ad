"""VIPER (Bastani et al., 2018) with uniform sampling, as the paper runs it: a decision tree on the raw observation,
grown by DAgger-style aggregation. Iteration 0 fits the black box's own data; each later iteration runs the current
tree, labels the states it visits with the black box's actions, adds them and refits. The tree whose own rollouts
scored best is kept (VIPER's selection; uniform sampling instead of Q-weighted, since Q-values are not at hand).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pwconvert.baselines.common import Setting
from pwconvert.pipeline.collect import Policy, run_episodes

ITERATIONS = 6
EPISODES_PER_ITERATION = 10
MAX_DEPTH = 8
ROLLOUT_SEED = 3_000_000  # distinct from the data and evaluation seeds


@dataclass
class ViperResult:
    tree: object
    scores: list[float]
    """Mean return of each iteration's tree over its own DAgger rollouts."""
    states: int
    """Size of the aggregated dataset at the end."""


def _tree(discrete: bool, seed: int):
    from sklearn.tree import DecisionTreeClassifier, DecisionTreeRegressor

    return (DecisionTreeClassifier if discrete else DecisionTreeRegressor)(max_depth=MAX_DEPTH, random_state=seed)


def tree_policy(tree, setting: Setting) -> Policy:
    space = setting.actions.space

    def act(obs: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        flat = obs.reshape(len(obs), -1)
        if space.discrete:
            return tree.predict(flat).astype(np.int64), {}
        return space.to_env(tree.predict(flat).reshape(len(obs), space.size)), {}

    return act


def fit_viper(setting: Setting, seed: int, iterations: int = ITERATIONS, episodes: int = EPISODES_PER_ITERATION) -> ViperResult:
    space = setting.actions.space
    train = setting.splits.train
    states = setting.data.obs[train].reshape(len(train), -1)
    labels = setting.data.actions[train]
    best, best_score, scores = None, -np.inf, []
    for iteration in range(iterations):
        tree = _tree(space.discrete, seed).fit(states, labels)
        visited = run_episodes(setting.manifest.env, tree_policy(tree, setting), seed=ROLLOUT_SEED + 1000 * seed + episodes * iteration, episodes=episodes)
        score = visited.return_stats()["mean"]
        scores.append(score)
        if score > best_score:
            best, best_score = tree, score
        expert, _ = setting.black_box.act(visited.obs, setting.actions)  # DAgger: the black box labels what the tree met
        states = np.concatenate([states, visited.obs.reshape(len(visited), -1)])
        labels = np.concatenate([labels, expert])
    return ViperResult(best, scores, len(states))


def train_viper(setting: Setting, seed: int) -> Policy:
    return tree_policy(fit_viper(setting, seed).tree, setting)
