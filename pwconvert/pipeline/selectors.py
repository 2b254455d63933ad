"""Automatic prototype selectors, the `{select: NAME}` choices of a manifest: one function per selector.

A selector sees the training rows not yet taken by another prototype and returns the row of its choice (or raises
NoCandidate). A new selector is a function here and its name in SELECTORS; schemas/manifest.schema.json lists the
names for editors (tests/test_prototypes.py checks the two agree).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pwconvert.pipeline.collect import Trajectories
from pwconvert.pipeline.scores import (
    DISTINCT_SHARE,
    MIN_STEP_GAP,
    margins,
    nearest_distance,
    step_gaps,
    typical_distance,
    typicality,
)
from pwconvert.spaces import ActionSpace

CONFIDENT_SHARE = 0.2
"""`confident` chooses among the action's states where the black box is surest: this top share by margin."""
FALLBACK_STATES = 2000
"""Where no sure state is far enough from the other actions' prototypes, the most distinct of this many of the
surest is taken."""


class NoCandidate(Exception):
    """The selector finds no state it may choose; the message says why (the caller adds where and the fix)."""


@dataclass(frozen=True)
class Chosen:
    """A prototype chosen before this one: the row it came from (None for a file) and its state."""

    row: int | None
    action: int
    state: np.ndarray


@dataclass(frozen=True)
class Candidates:
    data: Trajectories
    rows: np.ndarray
    """Training rows still free (no other prototype took them)."""
    train_rows: np.ndarray
    """Every training row (for statistics of a whole action, such as its mean latent)."""
    action: int
    """Index of the action (or action dimension) the prototype drives."""
    action_space: ActionSpace
    seed: tuple[int, int]
    """(training seed, the prototype's position in the bundle): for seeded choices."""
    chosen: tuple[Chosen, ...] = ()
    """The prototypes chosen before this one, in bundle order."""
    q_values: bool = False
    """Whether the black box's outputs are action values (its confidence is then a value margin)."""


@dataclass(frozen=True)
class Selector:
    choose: Callable[[Candidates], int]
    discrete_only: bool = False


def class_mean(c: Candidates) -> int:
    """The paper's choice: the free state whose latent is nearest the mean latent of the action's training states."""
    latents, chose = c.data.extras["latents"], c.data.actions - c.action_space.start
    own = c.rows[chose[c.rows] == c.action]
    if len(own) == 0:
        raise NoCandidate(f"the black box never chose this action in {len(c.train_rows)} training states")
    mean = latents[c.train_rows[chose[c.train_rows] == c.action]].mean(axis=0)
    return int(own[np.argmin(np.sum((latents[own] - mean) ** 2, axis=1))])


def confident(c: Candidates) -> int:
    """A clear example of the action: typical, confident, distinct, as the paper's user study asks of prototypes.

    Among the action's free training states in the top CONFIDENT_SHARE by the black box's margin, the densest in
    latent space (most like the action's other states) that is at least DISTINCT_SHARE of the typical distance
    between visited states from every other action's prototype, in observation space and in latent space (wrap's
    look-alike warning judges both), and at least MIN_STEP_GAP steps from any prototype of the same episode.
    Where no sure state is that far, the most distinct sure state is taken (wrap warns). Where the black box chose
    the action in no free state that far from the earlier prototypes (an action it never or rarely takes), the state
    where it comes closest to choosing it is taken, as `{ideal: one-hot}` would, so that a starter manifest wraps
    any agent; wrap warns that the prototype does not show the action chosen.
    """
    data, chose = c.data, c.data.actions - c.action_space.start
    outputs = data.extras["outputs"]
    earlier = np.array([p.row for p in c.chosen if p.row is not None], np.int64)
    own = c.rows[chose[c.rows] == c.action]
    own = own[step_gaps(data, own, earlier) >= MIN_STEP_GAP]
    if len(own) == 0:
        return _closest(c, earlier)
    own_train = c.train_rows[chose[c.train_rows] == c.action]
    threshold = np.quantile(margins(outputs[own_train], c.action, c.q_values), 1 - CONFIDENT_SHARE)
    sure = margins(outputs[own], c.action, c.q_values)
    latents = data.extras["latents"]
    others = [p for p in c.chosen if p.action != c.action]
    others_obs = np.stack([p.state for p in others]) if others else np.empty((0, *np.shape(data.obs[own[0]])), np.float32)
    others_latents = latents[np.array([p.row for p in others if p.row is not None], np.int64)]  # a state from a file has no latent yet
    far_obs = DISTINCT_SHARE * typical_distance(data.obs, c.train_rows, c.seed[0])
    far_latent = DISTINCT_SHARE * typical_distance(latents, c.train_rows, c.seed[0])

    def apart(rows: np.ndarray) -> np.ndarray:
        """Each row's distance to the nearest other action's prototype over the distance required, in the space where
        that ratio is smaller: 1 or more is far enough in both."""
        ratios = [nearest_distance(values[rows], theirs) / far if far > 0 else np.full(len(rows), np.inf)
                  for values, theirs, far in ((data.obs, others_obs, far_obs), (latents, others_latents, far_latent))]
        return np.minimum(*ratios)

    confident_rows = own[sure >= threshold]
    order = confident_rows[np.argsort(-typicality(latents, confident_rows, own_train, c.seed[0]), kind="stable")]
    for start in range(0, len(order), 256):
        chunk = order[start:start + 256]
        ok = np.flatnonzero(apart(chunk) >= 1.0)
        if len(ok):
            return int(chunk[ok[0]])
    pool = confident_rows if len(confident_rows) else own
    surest = pool[np.argsort(-margins(outputs[pool], c.action, c.q_values), kind="stable")[:FALLBACK_STATES]]
    return int(surest[np.argmax(apart(surest))])


def _closest(c: Candidates, earlier: np.ndarray) -> int:
    """The free state where the black box comes closest to choosing the action (its largest margin), away from the
    earlier prototypes' moments where any state is."""
    if len(c.rows) == 0:
        raise NoCandidate(f"every one of the {len(c.train_rows)} training states is another prototype's")
    apart = c.rows[step_gaps(c.data, c.rows, earlier) >= MIN_STEP_GAP]
    pool = apart if len(apart) else c.rows
    return int(pool[np.argmax(margins(c.data.extras["outputs"][pool], c.action, c.q_values))])


def random_state(c: Candidates) -> int:
    """A seeded draw from the free training states (for sensitivity studies, as in the paper's section 5.2)."""
    return int(np.random.default_rng(list(c.seed)).choice(c.rows))


SELECTORS: dict[str, Selector] = {
    "confident": Selector(confident, discrete_only=True),
    "class_mean": Selector(class_mean, discrete_only=True),
    "random": Selector(random_state),
}
