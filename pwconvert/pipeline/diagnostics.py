"""Warnings about the collected data and the prototypes that a wrap says out loud (one line each on stderr, kept in
bundle.json).

Two situations quietly make the held-out figures meaningless: a deterministic environment and a greedy agent repeat
the same episode (the held-out episodes are then copies of the training ones), and with fewer than 5 episodes the
split falls back to contiguous blocks of states (held-out states then come from the episodes trained on). And two
make an explanation misleading to a person: prototypes of different actions that look alike (or are one moment of
one episode), and a prototype where the black box itself is unsure of the action it stands for.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

from pwconvert.pipeline import scores
from pwconvert.pipeline.collect import Trajectories
from pwconvert.pipeline.select import PrototypeChoice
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
        tell(found)
    return found


def tell(warnings: list[str]) -> None:
    """One stderr line per warning."""
    for warning in warnings:
        sys.stderr.write(f"pwconvert: warning: {warning}\n")
    sys.stderr.flush()


def prototype_clarity(
    chosen: list[PrototypeChoice], data: Trajectories, outputs: np.ndarray, latents: np.ndarray, discrete: bool, start: int, q_values: bool
) -> list[dict[str, Any]]:
    """Per prototype: the black box's confidence percentile there (discrete actions) and the warnings that apply.

    `outputs` and `latents` are the black box's on the prototype states. Confidence is judged against the visited
    states where the black box chose the same action; distances against the median of random visited pairs.
    """
    rows = np.arange(len(data))
    obs_scale = scores.typical_distance(data.obs, rows)
    latent_scale = scores.typical_distance(data.extras["latents"], rows)
    states = np.stack([p.state for p in chosen])
    found: list[dict[str, Any]] = [{"confidence_percentile": None, "warnings": []} for _ in chosen]
    labels = data.actions - start
    for j, proto in enumerate(chosen):
        if not discrete:
            continue
        own = data.extras["outputs"][labels == proto.action]
        at = scores.margins(outputs[[j]], proto.action, q_values)
        rank = float(scores.percentile(scores.margins(own, proto.action, q_values), at)[0]) if len(own) else 0.0
        found[j]["confidence_percentile"] = rank
        picks = int(np.argmax(outputs[j]))
        chosen_by_confident = proto.spec.state.kind == "select" and proto.spec.state.selector == "confident"
        if picks != proto.action and not len(own):
            found[j]["warnings"].append(
                f"prototype '{proto.spec.name}': the black box never chose action {proto.action + start} in the collected data, so no state shows it "
                f"choosing that action (here it chooses {picks + start}); people will read this prototype as behaviour the agent does not show"
            )
        elif picks != proto.action and chosen_by_confident:
            found[j]["warnings"].append(
                f"prototype '{proto.spec.name}': the black box chooses action {picks + start} there, not the action it stands for: it chose that action in only "
                f"{len(own)} of {len(data)} collected states, and the earlier prototypes took them or their moments, so {{select: confident}} took the state "
                "where it comes closest; give the action fewer prototypes, or collect more data"
            )
        elif picks != proto.action:
            found[j]["warnings"].append(f"prototype '{proto.spec.name}': the black box itself chooses action {picks + start} there, not the action it stands for; choose a state where it is sure ({{select: confident}})")
        elif rank < scores.UNSURE_SHARE:
            fix = (
                f"{{select: confident}} found no surer state the earlier prototypes left free, as the black box chose this action in only "
                f"{len(own)} of {len(data)} collected states: give the action fewer prototypes, or collect more data"
                if chosen_by_confident else "choose a surer state ({select: confident})"
            )
            found[j]["warnings"].append(
                f"prototype '{proto.spec.name}': the black box is unsure there (its confidence is above only {100 * rank:.0f}% of the states where it "
                f"chose this action), so people will misread what the prototype stands for; {fix}"
            )
    for j in range(len(chosen)):
        for i in range(j):
            a, b = chosen[i], chosen[j]
            for text in _alike(a, b, states[[i, j]], latents[[i, j]], obs_scale, latent_scale, data):
                found[i]["warnings"].append(text)
                found[j]["warnings"].append(text)
    return found


def _alike(a: PrototypeChoice, b: PrototypeChoice, states: np.ndarray, latents: np.ndarray, obs_scale: float, latent_scale: float, data: Trajectories) -> list[str]:
    """Why prototypes `a` and `b` are hard to tell apart, if they are."""
    pair, fix = f"prototypes '{a.spec.name}' and '{b.spec.name}'", "choose another state for one of them ({select: confident} keeps them apart)"
    out = []
    if a.row is not None and b.row is not None and data.episode[a.row] == data.episode[b.row]:
        gap = abs(int(data.step[a.row]) - int(data.step[b.row]))
        if gap < scores.MIN_STEP_GAP:
            out.append(f"{pair} are {gap} step{'s' if gap != 1 else ''} apart in one episode (episode {int(data.episode[a.row])}): one moment shown twice; {fix}")
    if a.action == b.action:
        return out
    for space, values, scale in (("observation", states, obs_scale), ("latent", latents, latent_scale)):
        distance = float(np.linalg.norm(scores.flat(values[:1]) - scores.flat(values[1:])))
        if distance < scores.DISTINCT_SHARE * scale:
            out.append(
                f"{pair} drive different actions but are near-identical in {space} space ({distance:.3g} apart, under "
                f"{100 * scores.DISTINCT_SHARE:.0f}% of the median {scale:.3g} between two visited states); {fix}"
            )
    return out
