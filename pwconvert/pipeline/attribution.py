"""How much of a bundle's reward gap one decision explains: the black box's own play after the first different action.

On the same seeds the bundle's and the black box's episodes are the same until the bundle first takes another
action than the black box would (the exploration draws are shared, pipeline.collect). Replaying the bundle's episode
through that action and letting the black box drive from there gives what the black box itself returns after that
one decision. Per episode the paired difference then splits in two, exactly:

    bundle - black box = (black box after the first different action - black box) + (bundle - black box after it)

The first part is what that single decision costs when the black box plays it out (in a chaotic environment one
flipped near-tie can cost a hundred steps); the second is what the bundle's own later play adds. Discrete actions
only: a continuous action is never exactly the black box's, so there is no first different one.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pwconvert.manifest import EnvSpec
from pwconvert.pipeline.collect import Policy, Trajectories, continue_episode, mean_se_std
from pwconvert.progress import Progress

REPLAY_ATOL = 1e-6
"""A replayed step's reward may differ from the recorded one by this much (float sums), and no more."""
NOT_REPLAYABLE = "the environment is not deterministic under its seed, so the black box cannot be replayed into the bundle's states"


def attribute_rewards(spec: EnvSpec, black_box: Policy, ours: Trajectories, theirs: Trajectories, progress: Progress | None = None) -> dict[str, Any]:
    """The split above, over the episodes both runs completed (schemas/evaluation.schema.json, reward_attribution).

    `ours`: the bundle's episodes, labelled with the black box's actions (extras['reference'], and its outputs in
    extras['reference_outputs']); `theirs`: the black box's own episodes on the same seeds. `progress` advances
    by one per episode of `ours`."""
    their_return = {int(s): float(r) for s, r, done in zip(theirs.episode_seeds, theirs.episode_returns, theirs.episode_complete) if done}
    first, later, episodes = [], [], []
    for e, seed in enumerate(ours.episode_seeds):
        if progress is not None:
            progress.advance(1)
        seed = int(seed)
        if not ours.episode_complete[e] or seed not in their_return:
            continue
        rows = np.flatnonzero(ours.episode == e)  # in step order
        different = ours.actions[rows] != ours.extras["reference"][rows]
        if ours.explored is not None:  # an explored step executed the same random action in both runs
            different &= ~ours.explored[rows]
        bundle_return, black_box_return = float(ours.episode_returns[e]), their_return[seed]
        if not different.any():
            if abs(bundle_return - black_box_return) > REPLAY_ATOL * max(1.0, len(rows)):
                return _unavailable(f"episode {e} (seed {seed}) took the black box's action at every step but returned {bundle_return:g} against its {black_box_return:g}: {NOT_REPLAYABLE}")
            first.append(0.0)
            later.append(bundle_return - black_box_return)
            continue
        step = int(np.argmax(different))
        prefix = ours.taken[rows[: step + 1]]
        after, replayed = continue_episode(spec, black_box, seed, prefix, ours.epsilon)
        recorded = ours.rewards[rows[: step + 1]] if ours.rewards is not None else replayed
        if not np.allclose(replayed, recorded, rtol=0.0, atol=REPLAY_ATOL):
            return _unavailable(f"replaying episode {e} (seed {seed}) did not repeat its recorded rewards: {NOT_REPLAYABLE}")
        first.append(after - black_box_return)
        later.append(bundle_return - after)
        row = rows[step]
        episodes.append({
            "episode": e, "seed": seed, "step": step,
            "bundle_action": ours.actions[row].item(), "black_box_action": ours.extras["reference"][row].item(),
            "black_box_outputs": [float(v) for v in np.ravel(ours.extras["reference_outputs"][row])],
            "bundle_return": bundle_return, "black_box_return": black_box_return, "black_box_after": after,
        })
    if not first:
        return _unavailable("no episode was completed by both policies")
    return {
        "episodes": len(first),
        "differing": len(episodes),
        "first_difference": _mean_se(first),
        "later_play": _mean_se(later),
        "per_episode": episodes,
    }


def _mean_se(values: list[float]) -> dict[str, float]:
    mean, se, _ = mean_se_std(values)
    return {"mean": mean, "se": se}


def _unavailable(why: str) -> dict[str, Any]:
    return {"unavailable": why}


GAP_HINT = 0.05
"""wrap points to `evaluate --attribute` when the bundle's mean reward is this fraction of the black box's below it."""


def gap_hint(evaluation: dict[str, Any], discrete: bool, evaluate: str) -> str | None:
    """The line wrap prints under a reward gap it cannot explain by itself (`evaluation`: wrap's metrics.evaluation;
    `evaluate`: the `pwconvert evaluate BUNDLE --agent AGENT ...` command that reruns it)."""
    ours, theirs = (evaluation.get(k) or {} for k in ("pwnet", "black_box"))
    if not discrete or "mean" not in ours or "mean" not in theirs or ours["mean"] >= theirs["mean"] - GAP_HINT * abs(theirs["mean"]):
        return None
    return (f"The bundle's reward is more than {GAP_HINT:.0%} below the black box's on these episodes. "
            f"`{evaluate} --attribute` splits the gap at each episode's first action that is not "
            "the black box's: what the black box itself returns after that one action, and what the bundle's later play adds.")
