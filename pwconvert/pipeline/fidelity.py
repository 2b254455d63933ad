"""Fidelity on the states the wrapper itself visits, the figure an explanation's truth rests on.

Held-out black-box episodes show how well the heads imitate the states the agent visits; once the wrapper drives,
its own small errors take it to states the agent would not reach, where imitation may be worse. pwconvert's
headline fidelity is therefore measured on the wrapper's own trajectories, with the black box labelling every state.
For agents whose outputs are action values (the DQN family), near-tied values make exact agreement a poor measure
of behaviour, so the share of states where the black box values the wrapper's action within 1% of its best action's
value is reported beside it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pwconvert.spaces import ActionSpace

NEAR_TIE = 0.01
"""The wrapper's action counts as a near-tie when the black box values it within this fraction of its best value."""


def near_tie_agreement(values: np.ndarray, chosen: np.ndarray, start: int = 0) -> float:
    """Share of states where Q(s, chosen) >= max_a Q(s, a) - NEAR_TIE * |max_a Q(s, a)|; values (N, M), chosen (N,)."""
    if len(values) == 0:
        return float("nan")
    best = values.max(axis=1)
    taken = values[np.arange(len(values)), np.asarray(chosen, np.int64) - start]
    return float(np.mean(taken >= best - NEAR_TIE * np.abs(best)))


def on_policy(space: ActionSpace, chosen: np.ndarray, reference: np.ndarray, outputs: np.ndarray | None, q_values: bool,
              episode: np.ndarray | None = None, seeds: np.ndarray | None = None) -> dict[str, Any]:
    """The wrapper's actions against the black box's on the same (wrapper-visited) states; with each state's
    `episode`, also the figure's standard error ("se"), and with the episodes' `seeds`, the episodes that hold the
    most of its shortfall ("worst_episodes")."""
    terms = space.fidelity_terms(chosen, reference)
    metric = "accuracy" if space.discrete else "mse"
    result: dict[str, Any] = {"metric": metric, "value": float(np.mean(terms)), "states": int(len(chosen))}
    if episode is not None:
        result["se"] = clustered_se(terms, episode)
        if seeds is not None:
            result["worst_episodes"] = worst_episodes(terms, metric, episode, seeds)
    if q_values and space.discrete and outputs is not None:
        result["near_tie"] = near_tie_agreement(outputs, chosen, space.start)
        result["near_tie_margin"] = NEAR_TIE
    return result


def clustered_se(terms: np.ndarray, episode: np.ndarray) -> float:
    """Standard error of the mean of per-state `terms`, with episodes as the independent units (a state's neighbours
    in its episode are not independent of it); 0 with fewer than two episodes."""
    ids, cluster = np.unique(episode, return_inverse=True)
    if len(ids) < 2:
        return 0.0
    mean = float(np.mean(terms))
    residuals = np.bincount(cluster, weights=terms - mean, minlength=len(ids))
    return float(np.sqrt(len(ids) / (len(ids) - 1) * np.sum(residuals ** 2)) / len(terms))


def per_episode(space: ActionSpace, chosen: np.ndarray, reference: np.ndarray, episode: np.ndarray) -> dict[str, float]:
    """The mean of the episodes' own agreements (or MSEs), each episode weighing the same, and its standard error
    over episodes (0 with fewer than two). DAgger compares its rounds by this rather than by the figure pooled over
    states: a round has few episodes, and pooled, one long episode (a lander that hovers until the time limit) can
    decide which round looks best and when the rounds stop."""
    terms = space.fidelity_terms(chosen, reference)
    ids, cluster = np.unique(episode, return_inverse=True)
    means = np.bincount(cluster, weights=terms) / np.bincount(cluster)
    se = float(np.std(means, ddof=1) / np.sqrt(len(ids))) if len(ids) > 1 else 0.0
    return {"value": float(np.mean(means)), "se": se}


WORST_EPISODES = 3
"""Episodes named where the wrapper disagrees most."""


def worst_episodes(terms: np.ndarray, metric: str, episode: np.ndarray, seeds: np.ndarray, count: int = WORST_EPISODES) -> list[dict[str, Any]]:
    """The `count` episodes holding the most of the figure's shortfall (disagreeing states for accuracy, squared
    error for MSE), most first: each one's seed, states, own figure and share of the whole shortfall. A figure
    pooled over few episodes can rest on one long episode that the wrapper spends where it gets the black box wrong
    (a lander on its legs that never comes to rest); its seed replays it. Empty where there is no shortfall."""
    shortfall = 1.0 - terms if metric == "accuracy" else terms
    ids = np.asarray(episode, np.int64)
    per_episode = np.bincount(ids, weights=shortfall, minlength=len(seeds))
    total = float(per_episode.sum())
    if total <= 0:
        return []
    states = np.bincount(ids, minlength=len(seeds))
    figure = np.bincount(ids, weights=terms, minlength=len(seeds)) / np.maximum(states, 1)
    order = [e for e in np.argsort(-per_episode, kind="stable")[:count] if per_episode[e] > 0]
    return [{"seed": int(seeds[e]), "states": int(states[e]), "value": float(figure[e]), "share": min(1.0, float(per_episode[e] / total))} for e in order]


def better(metric: str, score: float, best: float | None) -> bool:
    """Higher accuracy, lower MSE."""
    if best is None:
        return True
    return score > best if metric == "accuracy" else score < best


SIGNIFICANT = 1.0
"""A DAgger round improves on the best so far only by more than this many standard errors of the difference: an
agent still learning from the rounds (a DQN) gains one to two per round, a wrapper at its ceiling a fraction of one."""


def improved(metric: str, score: float, se: float, best: float | None, best_se: float) -> bool:
    """Whether `score` beats `best` by more than measurement noise (SIGNIFICANT standard errors of the difference)."""
    if best is None:
        return True
    gain = score - best if metric == "accuracy" else best - score
    return gain > SIGNIFICANT * float(np.hypot(se, best_se))
