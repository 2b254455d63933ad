"""`pwconvert init --propose K`: K candidate prototypes per action, for a person to choose from before naming them.

A name a person writes describes the picture they looked at. So the candidates are real states of a seeded
collection (the one `wrap` will make from the same manifest), each chosen as `select: confident` would choose it
(every candidate distinct from the other actions' and never near another in one episode), drawn on one sheet with
its scores, and written into the manifest as `{index: N}` with its `sha256` pin: the first candidate as the
prototype, the others as comments to swap in. A re-wrap on other data then fails loudly instead of renaming.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from PIL import Image

from pwconvert.errors import ManifestError
from pwconvert.manifest import Manifest
from pwconvert.pipeline import scores
from pwconvert.pipeline.collect import Trajectories
from pwconvert.pipeline.select import PrototypeChoice, state_sha256
from pwconvert.pipeline.selectors import Candidates, Chosen, NoCandidate, confident


@dataclass(frozen=True)
class Candidate:
    action: int
    row: int
    episode: int
    step: int
    confidence: float
    """Percentile of the black box's confidence among the visited states where it chose this action."""
    distinct: float | None
    """Observation distance to the nearest other action's candidate, over the median random-pair distance."""
    sha256: str
    chooses: int
    """The action the black box chooses at this state (another than `action` where it never chose that one in a free state)."""
    shown: bool
    """Whether the black box chooses `action` here."""

    def state(self) -> str:
        return f"{{index: {self.row}}}"

    def summary(self) -> str:
        apart = "" if self.distinct is None else f", {self.distinct:.2f}x the typical distance from other candidates"
        if not self.shown:
            return f"episode {self.episode} step {self.step}, as close as it comes to this action (it chooses action {self.chooses} here){apart}"
        surest = max(1, round(100 * (1 - self.confidence)))
        return f"episode {self.episode} step {self.step}, among the surest {surest}% of its action's states{apart}"


@dataclass(frozen=True)
class Proposal:
    data: Trajectories
    """The collection the candidates are rows of (wrap collects the same from the same manifest)."""
    candidates: list[list[Candidate]]
    """Per action, best first."""


def propose(manifest: Manifest, black_box, count: int) -> Proposal:
    """Up to `count` candidates per action, best first (each round gives every action one more, as `confident` picks)."""
    from pwconvert.pipeline.sources import collect_black_box
    from pwconvert.pipeline.train import split_rows

    space = black_box.action_map(_space(manifest)).space
    data = collect_black_box(black_box, manifest, black_box.action_map(space), show_progress=False)
    config = manifest.training
    train = split_rows(data.episode, config.holdout, config.validation, config.seed).train
    chosen: list[Chosen] = []
    rows: list[list[int]] = [[] for _ in manifest.actions]
    for _ in range(count):
        for action in range(len(manifest.actions)):
            free = np.setdiff1d(train, np.array([c.row for c in chosen], np.int64))
            # the action's own earlier candidates count as another action's here, so that its candidates differ too
            earlier = tuple(c if c.action != action else Chosen(c.row, -1, c.state) for c in chosen)
            try:
                row = confident(Candidates(data, free, train, action, space, (config.seed, action), earlier, black_box.q_values))
            except NoCandidate:
                continue
            chosen.append(Chosen(row, action, data.obs[row].copy()))
            rows[action].append(row)
    scale = scores.typical_distance(data.obs, np.arange(len(data)))
    labels, outputs = data.actions - space.start, data.extras["outputs"]
    found: list[list[Candidate]] = []
    for action, picked in enumerate(rows):
        if not picked:
            raise ManifestError(f"init --propose: every training state was taken before '{manifest.actions[action].name}' (action {action + space.start}) got a candidate; collect more data (data.episodes) or propose fewer candidates.")
        own = scores.margins(outputs[labels == action], action, black_box.q_values)
        others = np.stack([c.state for c in chosen if c.action != action]) if len(chosen) > len(picked) else None
        found.append([
            Candidate(
                action, row, int(data.episode[row]), int(data.step[row]),
                float(scores.percentile(own, scores.margins(outputs[[row]], action, black_box.q_values))[0]),
                None if others is None or scale == 0 else float(scores.nearest_distance(data.obs[[row]], others)[0] / scale),
                state_sha256(data.obs[row]), int(data.actions[row]), int(labels[row]) == action,
            )
            for row in picked
        ])
    return Proposal(data, found)


def _space(manifest: Manifest):
    from pwconvert.pipeline.envs import make_env, spaces_of

    env = make_env(manifest.env)
    try:
        return spaces_of(env, manifest.env)[1]
    finally:
        env.close()


def candidate_sheet(manifest: Manifest, proposal: Proposal) -> Image.Image:
    """One row per action, one card per candidate: its picture and its scores."""
    from pwconvert.explain.pictures import CARD_WIDTH, prototype_sheet
    from pwconvert.explain.views import agent_input, chart_scale, prototype_picture, prototype_scene
    from pwconvert.pipeline.envs import can_render, make_env

    data = proposal.data
    env = make_env(manifest.env)
    renders = can_render(env)
    env.close()
    protos = [(k, c, PrototypeChoice(replace(manifest.actions[c.action].prototypes[0], name=f"candidate #{k + 1}"), c.action, data.obs[c.row], c.row))
              for per in proposal.candidates for k, c in enumerate(per)]
    scale = chart_scale([agent_input(manifest.env, p.state) for _, _, p in protos])  # one scale for every chart of the sheet
    cards = []
    for k, c, proto in protos:
        picture = prototype_picture(proto, manifest, prototype_scene(proto, manifest, data, renders), manifest.actions[c.action].name, CARD_WIDTH, scale)
        cards.append((c.action, f"#{k + 1} {c.state()}", c.summary(), picture))
    return prototype_sheet(f"{manifest.name}: candidate prototypes (pick one per action, then name it)", [a.name for a in manifest.actions], cards)
