"""Warnings about the collected data that a wrap says out loud (one line each on stderr, kept in bundle.json).

Two situations quietly make the held-out figures meaningless: a deterministic environment and a greedy agent repeat
the same episode (the held-out episodes are then copies of the training ones), and with fewer than 5 episodes the
split falls back to contiguous blocks of states (held-out states then come from the episodes trained on).
"""

from __future__ import annotations

import sys

from pwconvert.pipeline.collect import Trajectories
from pwconvert.pipeline.train import MIN_EPISODES_FOR_EPISODE_SPLIT, Splits

REPEATED_SHARE = 0.5
"""Warn when at least this share of the collected episodes repeat another one exactly (executed actions and return)."""


def repeated_episodes(data: Trajectories) -> str | None:
    """The warning for identical (or mostly identical) episodes, or None."""
    total = len(data.episode_seeds)
    if total < 2:
        return None
    distinct = data.distinct_episodes()
    if total - distinct < REPEATED_SHARE * total:
        return None
    advice = (
        "set data.epsilon (0.05, as the PW-Net paper) so that the collection explores"
        if data.epsilon == 0
        else f"data.epsilon {data.epsilon:g} is not enough to vary them: raise it"
    )
    return (
        f"only {distinct} of the {total} collected episodes are distinct (the others repeat one exactly: same actions, "
        f"same return), so held-out fidelity is measured on copies of training episodes; {advice}"
    )


def block_split(data: Trajectories, splits: Splits) -> str | None:
    """The warning for the split's fallback to contiguous blocks of states, or None."""
    if splits.unit != "block":
        return None
    return (
        f"only {len(data.episode_seeds)} episodes (fewer than {MIN_EPISODES_FOR_EPISODE_SPLIT}): the data is split into "
        "contiguous blocks of states, not whole episodes, so held-out states come from episodes the heads trained on; "
        f"collect at least {MIN_EPISODES_FOR_EPISODE_SPLIT} episodes (data.episodes, or more data.steps)"
    )


def data_warnings(data: Trajectories, splits: Splits, say: bool = True) -> list[str]:
    """Every warning that applies, each written as one line on stderr when `say`."""
    found = [w for w in (repeated_episodes(data), block_split(data, splits)) if w]
    if say:
        for warning in found:
            sys.stderr.write(f"pwconvert: warning: {warning}\n")
            sys.stderr.flush()
    return found
