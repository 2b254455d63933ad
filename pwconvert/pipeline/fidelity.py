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


def on_policy(space: ActionSpace, chosen: np.ndarray, reference: np.ndarray, outputs: np.ndarray | None, q_values: bool) -> dict[str, Any]:
    """The wrapper's actions against the black box's on the same (wrapper-visited) states."""
    result: dict[str, Any] = {"metric": "accuracy" if space.discrete else "mse", "value": space.fidelity(chosen, reference), "states": int(len(chosen))}
    if q_values and space.discrete and outputs is not None:
        result["near_tie"] = near_tie_agreement(outputs, chosen, space.start)
        result["near_tie_margin"] = NEAR_TIE
    return result


def better(metric: str, score: float, best: float | None) -> bool:
    """Higher accuracy, lower MSE."""
    if best is None:
        return True
    return score > best if metric == "accuracy" else score < best
