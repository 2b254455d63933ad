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
from pwconvert.spaces import ActionSpace


class NoCandidate(Exception):
    """The selector finds no state it may choose; the message says why (the caller adds where and the fix)."""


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


def random_state(c: Candidates) -> int:
    """A seeded draw from the free training states (for sensitivity studies, as in the paper's section 5.2)."""
    return int(np.random.default_rng(list(c.seed)).choice(c.rows))


SELECTORS: dict[str, Selector] = {
    "class_mean": Selector(class_mean, discrete_only=True),
    "random": Selector(random_state),
}
