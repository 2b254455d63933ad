"""How good a prototype state is for a person: confident, typical, distinct, scored from the black box's own data.

The paper's user study: people predict the agent far better from clear prototypes than from ambiguous ones. A
clear prototype is one where the black box is sure of its action (confidence), that looks like many other states in
which it chose that action (typicality, density in latent space), and that cannot be mistaken for another action's
prototype (distance in observation space, and never a neighbouring step of the same episode). The `confident`
selector, wrap's prototype warnings and `init --propose` all score states with these functions.
"""

from __future__ import annotations

import numpy as np

from pwconvert.pipeline.collect import Trajectories

UNSURE_SHARE = 0.25
"""wrap warns when the black box's confidence at a prototype is in the bottom share of the action's visited states."""
MIN_STEP_GAP = 6
"""Two prototypes from one episode must be at least this many steps apart (within 5 steps they show one moment)."""
DISTINCT_SHARE = 0.5
"""Prototypes of different actions must be at least this share of the median distance between random visited
states apart, in observation space and in latent space."""
NEIGHBOURS = 10
"""Typicality: the mean latent distance to this many nearest states of the same action."""
REFERENCE_STATES = 2000
"""At most this many of the action's states (a seeded draw) are the neighbours typicality is measured against."""
PAIRS = 1000
"""Random state pairs the typical observation distance is the median of."""
CHUNK_ELEMENTS = 1 << 22
"""Observation elements per side that typical_distance holds as float64 at once (32 MB)."""


def margins(outputs: np.ndarray, action: int, q_values: bool) -> np.ndarray:
    """How sure the black box is of `action` in each state (higher: surer), from its own outputs.

    Value-based agents: the action-value margin Q[a] - max of the others. Policy agents: the log-odds of the action's
    probability, log p / (1 - p), monotone in p but without float32's saturation at p = 1 (ties break by margin).
    """
    outputs = np.asarray(outputs, np.float64)
    own = outputs[:, action]
    others = np.delete(outputs, action, axis=1)
    if others.shape[1] == 0:
        return np.zeros(len(outputs))
    if q_values:
        return own - others.max(axis=1)
    top = others.max(axis=1, keepdims=True)
    return own - (top[:, 0] + np.log(np.exp(others - top).sum(axis=1)))


def probabilities(outputs: np.ndarray, action: int) -> np.ndarray:
    """The softmax probability of `action` (a policy agent's own probability; for Q-values, their softmax)."""
    outputs = np.asarray(outputs, np.float64)
    e = np.exp(outputs - outputs.max(axis=1, keepdims=True))
    return e[:, action] / e.sum(axis=1)


def percentile(values: np.ndarray, at: np.ndarray | float) -> np.ndarray:
    """Share of `values` at or below each of `at`: 1.0 is the surest of them all."""
    ordered = np.sort(np.asarray(values, np.float64))
    return np.searchsorted(ordered, np.asarray(at, np.float64), side="right") / max(len(ordered), 1)


def typicality(latents: np.ndarray, rows: np.ndarray, reference: np.ndarray, seed: int = 0) -> np.ndarray:
    """Minus the mean latent distance from each of `rows` to its nearest `reference` states (higher: denser)."""
    if len(reference) > REFERENCE_STATES:
        reference = np.sort(np.random.default_rng(seed).choice(reference, REFERENCE_STATES, replace=False))
    ref = latents[reference].astype(np.float64)
    ref_sq = np.sum(ref**2, axis=1)
    k = min(NEIGHBOURS + 1, len(reference))  # + 1: a state is its own nearest neighbour when it is in the reference
    out = np.empty(len(rows))
    for start in range(0, len(rows), 512):
        chunk = latents[rows[start:start + 512]].astype(np.float64)
        d2 = np.maximum(np.sum(chunk**2, axis=1)[:, None] + ref_sq[None, :] - 2 * chunk @ ref.T, 0.0)
        nearest = np.sqrt(np.partition(d2, k - 1, axis=1)[:, :k])
        out[start:start + 512] = -nearest.mean(axis=1)
    return out


def flat(obs: np.ndarray) -> np.ndarray:
    """Observations as float64 vectors, for distances."""
    obs = np.asarray(obs)
    return obs.reshape(len(obs), -1).astype(np.float64)


def typical_distance(values: np.ndarray, rows: np.ndarray, seed: int = 0) -> float:
    """The median distance between random pairs of `rows` of `values` (observations, or latents): the scale that
    'near-identical' is judged on."""
    rng = np.random.default_rng(seed)
    a, b = rng.choice(rows, PAIRS), rng.choice(rows, PAIRS)
    keep = a != b
    if not keep.any():
        return 0.0
    a, b = a[keep], b[keep]
    # a few pairs at a time: all of them as float64 would be gigabytes for stacks of raw Atari frames
    per_chunk = max(1, CHUNK_ELEMENTS // max(1, int(np.prod(values.shape[1:], dtype=np.int64))))
    distances = [np.linalg.norm(flat(values[a[i:i + per_chunk]]) - flat(values[b[i:i + per_chunk]]), axis=1) for i in range(0, len(a), per_chunk)]
    return float(np.median(np.concatenate(distances)))


def step_gaps(data: Trajectories, rows: np.ndarray, others: np.ndarray) -> np.ndarray:
    """For each of `rows`, the smallest step gap to any of `others` in the same episode (a large number if none)."""
    gaps = np.full(len(rows), np.iinfo(np.int32).max, np.int64)
    for other in others:
        same = data.episode[rows] == data.episode[other]
        gaps[same] = np.minimum(gaps[same], np.abs(data.step[rows][same].astype(np.int64) - int(data.step[other])))
    return gaps


def nearest_distance(states: np.ndarray, others: np.ndarray) -> np.ndarray:
    """For each state (an observation, or a latent), its distance to the nearest of `others` (inf if there are none)."""
    if len(others) == 0:
        return np.full(len(states), np.inf)
    a, b = flat(states), flat(others)
    return np.sqrt(np.maximum(np.sum(a**2, axis=1)[:, None] + np.sum(b**2, axis=1)[None, :] - 2 * a @ b.T, 0.0)).min(axis=1)
